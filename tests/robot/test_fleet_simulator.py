"""One process simulating several robots (services/robot/fleet.py), over a real Zenoh router on 127.0.0.1.

The same physics as one process per robot (byte for byte, robot i with seed + i), each robot only its own
commands, watchdog and faults, and each robot's own record folder and metrics.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest

from services.launcher import SIM_ROBOTS_ENV, fleet_plan
from services.robot.fleet import parse_configs, parse_robot_ids, robot_settings
from shared.bus import AliveSet, Inbox
from shared.keys import Topic
from shared.messages import Fault, FaultKind, WheelCmd, WheelState
from shared.settings import Settings, SettingsError
from tests.conftest import settings_for
from tests.robot.test_node import run_lockstep_once


def test_robot_ids_and_per_robot_configs_are_checked() -> None:
    assert parse_robot_ids(" r1,west-2 ") == ["r1", "west-2"]
    for bad in ("", ",", "r1,r1", "a/b", "r 1"):
        with pytest.raises(SettingsError):
            parse_robot_ids(bad)
    assert parse_configs("", ["r1"]) == {}
    with pytest.raises(SettingsError, match="missing: r2"):
        parse_configs(f"r1={__file__}", ["r1", "r2"])
    with pytest.raises(SettingsError, match="not simulated here: r9"):
        parse_configs(f"r1={__file__},r9={__file__}", ["r1"])
    with pytest.raises(SettingsError, match="not ROBOT=PATH"):
        parse_configs("r1", ["r1"])
    with pytest.raises(SettingsError, match="is not a file"):
        parse_configs("r1=/no/such/file.json5", ["r1"])


def test_each_robot_gets_its_id_seed_plus_index_its_record_folder_and_config(tmp_path: Path) -> None:
    base = Settings().with_updates(seed=5, record={"directory": str(tmp_path)})
    cfg = tmp_path / "r2.json5"
    cfg.write_text("{}")
    r1, r2 = robot_settings(base, ["r1", "r2"], {"r2": cfg})
    assert (r1.robot_id, r1.seed, r1.record.directory) == ("r1", 5, tmp_path / "r1")
    assert (r2.robot_id, r2.seed, r2.record.directory, r2.bus.config_file) == ("r2", 6, tmp_path / "r2", cfg)
    assert r1.bus.config_file is None
    # The launcher: one simulator process instead of robot.<id>, the rest per robot as before.
    plan = fleet_plan(base, ["r1", "r2"], ["robot", "planner", "mission"], shared_simulator=True)
    assert [name for name, _, _ in plan] == ["robot", "planner.r1", "planner.r2", "mission"]
    assert plan[0][2] == {"GOALREACH_ROBOT_ID": "r1", "GOALREACH_SEED": "5", SIM_ROBOTS_ENV: "r1,r2"}
    assert plan[2][2] == {"GOALREACH_ROBOT_ID": "r2", "GOALREACH_SEED": "6"}


@pytest.mark.integration
def test_a_shared_simulator_robot_is_byte_identical_to_its_own_process(router, services, make_bus) -> None:
    """Robot sb of a simulator of (sa, sb) with seed 10 runs seed 11: its wheel states equal those of a
    robot process of its own with seed 11, and sa's time stands still meanwhile (no controller of its own)."""

    def shared_start(name: str, settings: Settings) -> object:
        return services(name, settings.with_updates(robot_id="sa", seed=10), env={SIM_ROBOTS_ENV: "sa,sb"})

    alone = run_lockstep_once(router, services, make_bus, seed=11, robot_id="ra")
    shared = run_lockstep_once(router, shared_start, make_bus, seed=11, robot_id="sb")
    assert len(shared) == 301
    # The robot id is not in the payload; everything but the epoch is compared byte for byte.
    assert shared == alone


@pytest.mark.integration
def test_each_robot_of_a_shared_simulator_follows_only_its_own_commands_and_faults(
    router, services, make_bus, tmp_path: Path
) -> None:
    metrics, record = tmp_path / "metrics", tmp_path / "record"
    settings = settings_for(router, clock={"mode": "realtime", "speed": 2.0}, robot_id="r1", record={
        "directory": str(record), "topics": [Topic.TRUTH.value]})  # fmt: skip
    proc = services("robot", settings, env={SIM_ROBOTS_ENV: "r1,r2", "GOALREACH_METRICS_DIR": str(metrics)})
    bus = make_bus(router, "actuator", robot_id="r1")
    states = {rid: Inbox() for rid in ("r1", "r2")}
    for rid, inbox in states.items():
        bus.subscribe_into(inbox, Topic.WHEEL_STATE, robot_id=rid)
    events = Inbox()
    bus.subscribe_into(events, Topic.FAULT_EVENT, robot_id="*")
    alive = AliveSet()
    bus.watch_alive(alive.update, robot_id="*")
    assert alive.wait_for("r1", {"robot"}, 20.0) and alive.wait_for("r2", {"robot"}, 20.0)
    # r2's front-left wheel sticks; r1 is driven, r2 is not. The fault is r2's, so r1's wheels all turn.
    make_bus(router, "mission", robot_id="r2").publisher(Topic.FAULT).put(
        Fault(stamp_s=0.0, fault_id="f-stuck", kind=FaultKind.WHEEL_STUCK, wheel=0)
    )
    pub = bus.publisher(Topic.WHEEL_CMD)
    r1_last: WheelState | None = None
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and (r1_last is None or r1_last.stamp_s < 3.0):
        item = states["r1"].get(0.5)
        if item is None:
            continue
        r1_last = item.msg
        pub.put(WheelCmd(stamp_s=item.msg.stamp_s, u=[0.3] * 4))
    assert r1_last is not None and r1_last.stamp_s >= 3.0, "r1's robot time did not advance"
    assert not r1_last.watchdog_tripped and min(r1_last.wheel_speed_mps) > 0.5, r1_last
    r2_all = []
    while (item := states["r2"].get(0.0)) is not None:
        r2_all.append(item.msg)
    assert r2_all and r2_all[-1].stamp_s >= 2.5, "r2's robot time runs beside r1's"
    assert all(s.watchdog_tripped for s in r2_all[-50:]), "r2 has no controller: its watchdog holds"
    # Measured speeds carry the encoders' noise (about 0.01 m/s): r2's stay there, r1's are above 0.5.
    assert max(abs(v) for s in r2_all for v in s.wheel_speed_mps) < 0.1, "r2 moved on r1's commands"
    proc.terminate()  # type: ignore[attr-defined]
    proc.wait(10)  # type: ignore[attr-defined]
    prom = (metrics / "robot.prom").read_text()
    for rid in ("r1", "r2"):
        assert re.search(rf'goalreach_service_info{{[^}}]*robot_id="{rid}"', prom), prom
    assert prom.count("# HELP goalreach_bus_messages_received") == 1
    # r1's commands were counted on r1's bus only.
    received = dict(re.findall(r'goalreach_bus_messages_received_total{robot_id="(\w+)",service="robot",'
                               r'topic="wheel_cmd"} (\S+)', prom))  # fmt: skip
    assert list(received) == ["r1"] and float(received["r1"]) > 100, prom
    for rid in ("r1", "r2"):
        lines = (record / rid / "robot.jsonl").read_text().splitlines()
        assert len(lines) >= 40, rid
    # Each robot's own record holds only its own world: r1 drove ahead, r2 never left the origin.
    x = {rid: json.loads((record / rid / "robot.jsonl").read_text().splitlines()[-1])["msg"]["x_m"]
         for rid in ("r1", "r2")}  # fmt: skip
    assert x["r1"] > 0.5 and abs(x["r2"]) < 1e-6, x
    # The fault was r2's: armed and applied on r2's keys, nothing on r1's.
    seen = []
    while (item := events.get(0.0)) is not None:
        seen.append((item.robot_id, item.msg.action))
    assert seen == [("r2", "armed"), ("r2", "applied")], seen
