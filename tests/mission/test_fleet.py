"""A fleet: one mission service for several robots, each robot's missions and faults its own.

The API test drives the real app and bridges in-process over stub buses (fast, every path). The
integration tests run ``goalreach up --robots 2 --lockstep --localization standin``, the real stack of each
robot on one router with one mission service, and check isolation on the bus: a fault injected on r2 brakes
r2 while r1's supervisor never commands anything but RUN and r1 reaches its goals.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from services.launcher import LaunchError, fleet_plan, parse_robots
from services.mission.app import create_app
from services.mission.bridge import Bridge
from services.mission.db import Database
from services.mission.fleet import Fleet
from services.mission.settings import MissionSettings
from shared.bus import AliveSet, Bus, Received, open_session
from shared.keys import Topic
from shared.messages import Command, MissionGoal, Mode, Transition
from shared.net import free_port
from shared.settings import BusSettings, Settings
from tests.mission.conftest import AUTH, REAL_STACK, TOKEN, wait_until
from tests.mission.stub import StubBus
from tests.mission.test_dashboard import launch, needs_chromium
from tests.test_launcher import alive, children_of

STACK = ("robot", "localization", "planner", "actuator", "supervisor", "mission")


def process_env(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/environ").read_bytes().decode(errors="replace").split("\0")


def stub_fleet(robots: tuple[str, ...] = ("r1", "r2")) -> tuple[Fleet, dict[str, StubBus]]:
    """Bridges of ``robots`` over stub buses, sharing one database and one liveliness view."""
    settings = MissionSettings(api_token=TOKEN, db_path=Path(":memory:"), fleet=robots)
    db = Database(":memory:")
    alive = AliveSet()
    buses = {r: StubBus(robot_id=r) for r in robots}
    bridges = {
        r: Bridge(buses[r], db, settings, robot_id=r, alive=alive)  # type: ignore[arg-type]
        for r in settings.robot_ids()
    }
    for r in robots:
        for service in ("supervisor", "localization", "robot", "mission"):
            alive.update(r, service, True)
    alive.update("r7", "robot", True)  # on the bus, not in GOALREACH_FLEET
    return Fleet(bridges, settings.common.robot_id, alive), buses


def test_fleet_plan_runs_each_robots_stack_under_its_id_and_one_mission_service() -> None:
    plan = fleet_plan(Settings().with_updates(seed=5), ["r1", "r2"], ["robot", "planner", "mission"])
    assert [name for name, _, _ in plan] == ["robot.r1", "planner.r1", "robot.r2", "planner.r2", "mission"]
    assert plan[2][1] == "robot" and plan[2][2] == {"GOALREACH_ROBOT_ID": "r2", "GOALREACH_SEED": "6"}
    assert plan[-1][2] == {"GOALREACH_ROBOT_ID": "r1", "GOALREACH_FLEET": "r1,r2"}
    assert parse_robots("3") == ["r1", "r2", "r3"]
    assert parse_robots(" west-1,r2 ") == ["west-1", "r2"]
    for bad in ("0", "300", "r1,r1", "r 1", "a/b", ","):
        with pytest.raises(LaunchError):
            parse_robots(bad)


def test_fleet_settings_default_to_the_one_robot_and_put_it_first() -> None:
    assert MissionSettings(api_token=TOKEN).robot_ids() == ("r1",)
    env = {"GOALREACH_FLEET": "r3, r1,r2", "GOALREACH_ROBOT_ID": "r2", "GOALREACH_API_TOKEN": TOKEN}
    assert MissionSettings.from_env(env).robot_ids() == ("r2", "r3", "r1")


def test_the_api_selects_a_robot_by_path_and_keeps_their_missions_apart() -> None:
    fleet, buses = stub_fleet()
    with TestClient(create_app(fleet.default.settings, fleet)) as client:
        robots = {r["robot_id"]: r for r in client.get("/api/v1/robots").json()["data"]}
        assert list(robots) == ["r1", "r2", "r7"]  # served first, in order, then others on the bus
        assert robots["r1"]["served"] and robots["r1"]["default"] and robots["r2"]["served"]
        assert not robots["r7"]["served"] and not robots["r2"]["default"]

        body = {"goals": [{"x": 3.0, "y": 0.0}], "safe_site": {"x": 0.0, "y": 0.0}}
        r2 = client.post("/api/v1/robots/r2/missions", json=body, headers=AUTH)
        assert r2.status_code == 201, r2.text
        m2 = r2.json()
        assert m2["robot_id"] == "r2" and r2.headers["Location"] == f"/api/v1/robots/r2/missions/{m2['id']}"
        # Published on r2's keys only.
        assert [type(msg) for _, msg in buses["r2"].sent] == [MissionGoal]
        assert buses["r1"].sent == []
        # One mission per robot, not per service: r1 takes its own while r2's runs.
        r1 = client.post("/api/v1/missions", json=body, headers=AUTH)
        assert r1.status_code == 201 and r1.json()["robot_id"] == "r1"
        assert r1.headers["Location"] == f"/api/v1/missions/{r1.json()['id']}"
        again = client.post("/api/v1/robots/r2/missions", json=body, headers=AUTH)
        assert again.status_code == 409 and again.json()["detail"] == "mission_in_progress"

        def ids(path: str) -> list[str]:
            return [m["id"] for m in client.get(path).json()["data"]]

        assert ids("/api/v1/missions") == ids("/api/v1/robots/r1/missions") == [r1.json()["id"]]
        assert ids("/api/v1/robots/r2/missions") == [m2["id"]]
        assert client.get(f"/api/v1/robots/r2/missions/{m2['id']}").status_code == 200
        # Another robot's mission is not found under this one (nor cancelled through it).
        assert client.get(f"/api/v1/missions/{m2['id']}").json()["detail"] == "mission_not_found"
        cancel = client.post(f"/api/v1/robots/r1/missions/{m2['id']}/cancel", headers=AUTH)
        assert cancel.status_code == 404

        fault = client.post("/api/v1/robots/r2/faults", json={"kind": "pose_dropout"}, headers=AUTH)
        assert fault.status_code == 201 and fault.json()["robot_id"] == "r2"
        assert [f["id"] for f in client.get("/api/v1/robots/r2/faults").json()["data"]] == [
            fault.json()["id"]
        ]
        assert client.get("/api/v1/faults").json()["count"] == 0
        assert client.get(f"/api/v1/faults/{fault.json()['id']}").status_code == 404

        assert client.get("/api/v1/robots/r2/telemetry").json()["robot_id"] == "r2"
        assert client.get("/api/v1/telemetry").json()["robot_id"] == "r1"
        for path in ("/api/v1/robots/r7/missions", "/api/v1/robots/r9/supervisor"):
            r = client.get(path)
            assert r.status_code == 404 and r.json()["detail"] == "robot_not_served", path
        assert client.get("/api/v1/robots/bad.id/missions").status_code == 404
        no_token = client.post("/api/v1/robots/r2/missions", json=body)
        assert no_token.status_code == 401
        assert client.get("/api/v1/health").json()["fleet"] == ["r1", "r2"]
        paths = set(client.get("/openapi.json").json()["paths"])
        for p in (
            "missions",
            "missions/{mission_id}",
            "supervisor",
            "faults",
            "telemetry",
            "telemetry/camera.png",
        ):
            assert f"/api/v1/robots/{{robot_id}}/{p}" in paths and f"/api/v1/{p}" in paths, p


# -- the real fleet over a real router -----------------------------------------------------------------


@dataclass
class BusWatch:
    """Every robot's commands and transitions, as a test-side subscriber sees them."""

    commands: dict[str, list[Mode]] = field(default_factory=dict)
    transitions: dict[str, list[Transition]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_message(self, item: Received) -> None:
        with self.lock:
            if isinstance(item.msg, Command):
                self.commands.setdefault(item.robot_id, []).append(item.msg.mode)
            elif isinstance(item.msg, Transition):
                self.transitions.setdefault(item.robot_id, []).append(item.msg)

    def modes(self, robot_id: str) -> set[Mode]:
        with self.lock:
            return set(self.commands.get(robot_id, []))

    def to_modes(self, robot_id: str) -> list[Mode]:
        with self.lock:
            return [t.to_mode for t in self.transitions.get(robot_id, [])]


@dataclass
class FleetUp:
    proc: subprocess.Popen[bytes]
    client: httpx.Client
    base_url: str
    watch: BusWatch


@pytest.fixture(scope="module")
def fleet_up(tmp_path_factory) -> Iterator[FleetUp]:
    if not REAL_STACK:
        pytest.skip("the planner or actuator (or its feedforward maps) is missing")
    out = tmp_path_factory.mktemp("fleet")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    env = {
        **os.environ,
        "GOALREACH_API_TOKEN": TOKEN,
        "GOALREACH_HTTP_PORT": str(port),
        "GOALREACH_DB_PATH": str(out / "mission.sqlite3"),
        "GOALREACH_STATE_DIR": str(out / "state"),
        "GOALREACH_LOG_LEVEL": "WARNING",
        "GOALREACH_LOCKSTEP_TIMEOUT_S": "2.0",
    }
    argv = [sys.executable, "-m", "services.cli", "up", "--robots", "2", "--lockstep", "--localization",
            "standin", "--listen", endpoint]  # fmt: skip
    log = open(out / "up.log", "wb")  # noqa: SIM115 - closed at teardown
    proc = subprocess.Popen(argv, env=env, stdout=log, stderr=log)
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0)
    watch = BusWatch()
    try:
        with open_session(BusSettings(connect=[endpoint], connect_timeout_s=20.0)) as session:
            bus = Bus(session, "r1", "tester")
            try:
                bus.subscribe(Topic.COMMAND, watch.on_message, robot_id="*")
                bus.subscribe(Topic.TRANSITION, watch.on_message, robot_id="*")

                def healthy() -> bool:
                    assert proc.poll() is None, (out / "up.log").read_text()[-3000:]
                    try:
                        robots = client.get("/api/v1/robots").json()["data"]
                    except httpx.HTTPError:
                        return False
                    if sum(r["served"] and r["healthy"] for r in robots) != 2:
                        return False
                    # Robot time known to the mission service: "after" fault triggers need it.
                    return all(
                        client.get(f"/api/v1/robots/{rid}/telemetry").json()["robot_s"] is not None
                        for rid in ("r1", "r2")
                    )

                wait_until(healthy, 120.0, "both robots' stacks and the mission service", poll_s=0.3)
                yield FleetUp(proc, client, f"http://127.0.0.1:{port}", watch)
            finally:
                bus.close()
    finally:
        client.close()
        kids = children_of(proc.pid)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()
            log.close()
        deadline = time.monotonic() + 10
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert code == 0, (out / "up.log").read_text()[-3000:]
        assert not any(alive(k) for k in kids), "a child outlived goalreach up --robots"


@pytest.mark.integration
def test_up_robots_runs_one_stack_per_robot_and_one_mission_service(fleet_up) -> None:
    kids = children_of(fleet_up.proc.pid)
    # router + 5 services per robot + one mission service
    assert len(kids) == 1 + 5 * 2 + 1, kids
    robots = {r["robot_id"]: r for r in fleet_up.client.get("/api/v1/robots").json()["data"]}
    for rid in ("r1", "r2"):
        assert {s["name"] for s in robots[rid]["services"] if s["alive"]} >= set(STACK), robots[rid]


@pytest.mark.integration
@pytest.mark.slow
def test_a_fault_on_r2_brakes_r2_and_never_touches_r1(fleet_up) -> None:
    c, watch = fleet_up.client, fleet_up.watch

    def post(path: str, body: object) -> dict:
        r = c.post(path, json=body, headers=AUTH)
        assert r.status_code == 201, r.text
        return r.json()

    # Both drive ahead (+x, the start heading); r1 goes further, so it is still driving when r2 is hit (at
    # 3 robot s, well under a metre along at the planner's top speed of 0.25 m/s).
    m1 = post("/api/v1/robots/r1/missions", {"goals": [{"x": 5.0, "y": 0.0}]})
    pose_jump = {
        "kind": "pose_jump",
        "magnitude": 0.5,
        "duration_s": 0.25,
        "trigger": {"type": "after", "after_s": 3.0},
    }
    m2 = post("/api/v1/robots/r2/missions", {"goals": [{"x": 4.0, "y": 0.0}], "faults": [pose_jump]})

    def mission(rid: str, mid: str) -> dict:
        return c.get(f"/api/v1/robots/{rid}/missions/{mid}").json()

    wait_until(lambda: Mode.BRAKE in watch.to_modes("r2"), 90.0, "r2's supervisor to brake on the fault")
    # r1 was on its way when r2 braked (so "never touched" covers r1 driving, not r1 at rest).
    assert mission("r1", m1["id"])["state"] == "running"
    done = wait_until(
        lambda: (m := mission("r1", m1["id"]))["state"] in ("completed", "failed", "awaiting_ack") and m,
        120.0,
        "r1's mission to end",
        poll_s=0.3,
    )
    assert done["state"] == "completed", done  # type: ignore[index]
    assert done["goals"][0]["state"] == "reached" and done["goals"][0]["error_m"] <= 0.1  # type: ignore[index]
    # r1's supervisor never left RUN, and never commanded anything else, while r2 braked.
    assert Mode.BRAKE not in watch.to_modes("r1") and watch.modes("r1") == {Mode.RUN}, watch.to_modes("r1")
    assert Mode.BRAKE in watch.modes("r2")
    state2 = mission("r2", m2["id"])
    assert state2["state"] != "completed" and state2["goals"][0]["state"] != "reached", state2

    # The API keeps them apart: each robot lists its own mission and faults.
    assert [m["id"] for m in c.get("/api/v1/robots/r1/missions").json()["data"]] == [m1["id"]]
    assert [m["id"] for m in c.get("/api/v1/robots/r2/missions").json()["data"]] == [m2["id"]]
    assert c.get("/api/v1/robots/r1/faults").json()["count"] == 0
    faults2 = c.get("/api/v1/robots/r2/faults").json()["data"]
    assert [f["id"] for f in faults2] == m2["fault_ids"] and faults2[0]["detected"], faults2
    sup = {rid: c.get(f"/api/v1/robots/{rid}/supervisor").json() for rid in ("r1", "r2")}
    assert sup["r1"]["mode"] == "RUN" and not sup["r1"]["latched"], sup
    assert sup["r2"]["mission_id"] == m2["id"] and sup["r1"]["mission_id"] == m1["id"], sup


@pytest.mark.integration
@needs_chromium
def test_dashboard_follows_the_selected_robot(fleet_up) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page()
            page.goto(fleet_up.base_url + "/", timeout=30_000)
            page.wait_for_function(
                "document.getElementById('robot-select').options.length === 2", timeout=20_000
            )
            assert page.eval_on_selector_all("#robot-select option", "os => os.map(o => o.value)") == [
                "r1",
                "r2",
            ]
            page.wait_for_function(
                "document.getElementById('robot-id').textContent === 'robot r1'", timeout=20_000
            )
            page.select_option("#robot-select", "r2")
            page.wait_for_function(
                "document.getElementById('robot-id').textContent === 'robot r2'", timeout=20_000
            )
            assert "robot=r2" in page.url
            # The tables follow: r2's missions only (the isolation test's, when it ran first), none of r1's.
            r2_ids = sorted(m["id"] for m in fleet_up.client.get("/api/v1/robots/r2/missions").json()["data"])
            page.wait_for_function(
                "ids => JSON.stringify([...document.querySelectorAll('#missions tbody tr')]"
                ".map(r => r.dataset.id).sort()) === JSON.stringify(ids)",
                arg=r2_ids,
                timeout=10_000,
            )
        finally:
            browser.close()


@pytest.mark.integration
@pytest.mark.slow
def test_up_secure_robots_runs_each_robot_under_its_own_identities(tmp_path: Path) -> None:
    """`up --secure DIR --robots 2 --shared-simulator`: TLS and the ACL of `deploy init --robots r1,r2`, one
    simulator process with a session per robot under that robot's identity; both robots drive."""
    if not REAL_STACK:
        pytest.skip("the planner or actuator (or its feedforward maps) is missing")
    from services.deploy.init import init

    deployment = init(tmp_path / "deploy", ["r1", "r2"])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    env = {
        **os.environ,
        "GOALREACH_API_TOKEN": TOKEN,
        "GOALREACH_HTTP_PORT": str(port),
        "GOALREACH_DB_PATH": str(tmp_path / "mission.sqlite3"),
        "GOALREACH_STATE_DIR": str(tmp_path / "state"),
        "GOALREACH_LOG_LEVEL": "WARNING",
        "GOALREACH_LOCKSTEP_TIMEOUT_S": "2.0",
    }
    argv = [sys.executable, "-m", "services.cli", "up", "--secure", str(deployment.directory),
            "--robots", "2", "--shared-simulator", "--lockstep", "--localization", "standin",
            "--listen", endpoint]  # fmt: skip
    log_path = tmp_path / "up.log"
    with log_path.open("wb") as log, httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as c:
        proc = subprocess.Popen(argv, env=env, stdout=log, stderr=log)
        try:

            def healthy() -> bool:
                assert proc.poll() is None, log_path.read_text()[-3000:]
                try:
                    robots = c.get("/api/v1/robots").json()["data"]
                except httpx.HTTPError:
                    return False
                return sum(r["served"] and r["healthy"] for r in robots) == 2

            wait_until(healthy, 120.0, "both robots over TLS", poll_s=0.3)
            # Each process runs under its own identity: planner.r2 is r2's planner, mission is the fleet's.
            planners, simulators = set(), []
            for kid in children_of(proc.pid):
                argv_kid = Path(f"/proc/{kid}/cmdline").read_bytes().split(b"\0")
                kv = dict(v.split("=", 1) for v in process_env(kid) if "=" in v)
                if b"services.planner" in argv_kid:
                    planners.add((kv["GOALREACH_ROBOT_ID"], kv["GOALREACH_ZENOH_CONFIG"]))
                elif b"services.robot" in argv_kid:
                    simulators.append(kv)
            assert planners == {(r, str(deployment.client_config("planner", r))) for r in ("r1", "r2")}
            # One simulator for both robots, each robot's session under its own robot identity.
            assert len(simulators) == 1 and simulators[0]["GOALREACH_SIM_ROBOTS"] == "r1,r2"
            assert "GOALREACH_ZENOH_CONFIG" not in simulators[0]
            assert simulators[0]["GOALREACH_SIM_ZENOH_CONFIGS"] == ",".join(
                f"{r}={deployment.client_config('robot', r)}" for r in ("r1", "r2")
            )
            r = c.post("/api/v1/robots/r2/missions", json={"goals": [{"x": 2.0, "y": 0.0}]}, headers=AUTH)
            assert r.status_code == 201, r.text
            done = wait_until(
                lambda: (m := c.get(r.headers["Location"]).json())["state"] in ("completed", "failed") and m,
                90.0,
                "r2's mission over TLS",
                poll_s=0.3,
            )
            assert done["state"] == "completed", done  # type: ignore[index]
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                assert proc.wait(30) == 0, log_path.read_text()[-3000:]
            finally:
                if proc.poll() is None:
                    proc.kill()


def test_fleet_experiment_counts_late_and_skipped_evaluations_from_the_timing_records(tmp_path: Path) -> None:
    from services.experiments.fleet import loop_timing

    # Truth at 10.00, 10.05, 10.10, 10.25 s (robot time); the supervisor answers 3 ms after each, except
    # 10.10 (80 ms: more than one period late); 10.15 and 10.20 were never evaluated (one skip).
    truth = {10.0: 100.0, 10.05: 100.05, 10.1: 100.1, 10.25: 100.25}
    answer = {10.0: 0.003, 10.05: 0.003, 10.1: 0.080, 10.25: 0.003}
    (tmp_path / "robot.timing.tsv").write_text("".join(f"{w}\tput\ttruth\t{s!r}\n" for s, w in truth.items()))
    (tmp_path / "supervisor.timing.tsv").write_text(
        "".join(f"{truth[s] + a}\tput\tcommand\t{s!r}\n" for s, a in answer.items())
    )
    got = loop_timing(tmp_path, 99.0, 101.0)
    assert (got["commands"], got["late"], got["skipped"]) == (4, 1, 1), got
    assert got["latency_ms_p50"] == pytest.approx(3.0, abs=0.01) and got["latency_ms_max"] == pytest.approx(
        80.0
    )
    assert got["robot_time_rate"] == pytest.approx(1.0, abs=0.05)
    # Outside the wall window nothing counts.
    assert loop_timing(tmp_path, 200.0, 300.0)["commands"] == 0


def test_fleet_experiment_takes_a_control_nice_level_and_names_it_in_the_table() -> None:
    from services.cli import build_parser
    from services.experiments.fleet import table

    args = build_parser().parse_args(["experiment", "fleet", "--robots", "2", "--control-nice", "-10"])
    assert args.control_nice == -10
    assert build_parser().parse_args(["experiment", "fleet"]).control_nice is None
    result = {"runs": [], "largest_ok": 0, "cpu_count": 2, "speed": 1.0, "seconds": 60.0}
    assert "nice" not in table({**result, "control_nice": None})
    assert "control processes at nice -10" in table({**result, "control_nice": -10})
