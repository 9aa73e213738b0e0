"""The impairment matrix (issue 14 item 4): its row grammar, and one short UDP row over a real router.

The matrix itself runs in real time for minutes a row: it is `goalreach experiment impair`, whose numbers
the README quotes; here only what can be checked in seconds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from services.experiments.impair import (
    ImpairedStack,
    ImpairSpec,
    RowSpecError,
    _body,
    _chaos_spec,
    _FaultWatch,
    _Goals,
    _inject,
    _relay_for,
    check_spec,
    parse_row,
    parse_rows,
    row_spec,
)
from shared.exitcodes import ExitCode
from shared.messages import FaultEvent, FaultKind, Truth

BASE = ImpairSpec(speed=1.0, goals=2, seed=0, fault="pose_jump")


def test_a_matrix_parses_into_rows_over_the_base() -> None:
    rows = parse_rows(
        "delay=10; delay=10,jitter=20 ;udp,loss=0.05;delay=50,profile=slow_links;bw=20000;partition,"
        "partition_s=4;udp,speed=2,goals=1,seed=3,fault=none",
        BASE,
    )
    assert [r.delay_ms for r in rows] == [10, 10, 0, 50, 0, 0, 0]
    assert rows[1].jitter_ms == 20 and rows[4].bandwidth_bps == 20000
    assert rows[2].udp and rows[2].loss == 0.05 and not rows[0].udp
    assert rows[3].profile == "slow_links" and rows[0].profile == "paper"
    assert rows[5].partition and rows[5].partition_s == 4
    last = rows[6]
    assert (last.speed, last.goals, last.seed, last.fault) == (2, 1, 3, None)
    assert all(r.fault == "pose_jump" for r in rows[:6]), "the base's fault unless a row says otherwise"
    assert BASE.delay_ms == 0 and not BASE.udp, "the base is not changed"


@pytest.mark.parametrize(
    "row", ["tcp,delay=10,jitter=5", "udp,loss=0.01,seed=4", "delay=50,profile=slow_links"]
)
def test_a_row_prints_back_as_a_row_that_parses_to_itself(row: str) -> None:
    spec = parse_row(row, BASE)
    assert parse_row(row_spec(spec), BASE) == spec, row_spec(spec)


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ("", "no rows"),
        ("delay=10;;udp", "empty row"),
        ("delay=10;", "empty row"),
        ("loss=0.01", "loss needs udp"),
        ("udp,loss=2", "loss=2 is out of range"),
        ("udp,loss=lots", "'lots' is not a number"),
        ("delay=-5", "delay=-5 is out of range"),
        ("delay=nan", "out of range"),
        ("bw=0", "bw=0 is out of range"),
        ("dealy=10", "unknown key 'dealy'"),
        ("udpp", "unknown flag 'udpp'"),
        ("delay=10,delay=20", "delay given twice"),
        ("tcp,udp", "both tcp and udp"),
        ("delay=", "delay= has no value"),
        ("delay=10,,udp", "an empty item"),
        ("goals=0", "goals must be between 1 and"),
        ("goals=two", "'two' is not an integer"),
        ("profile=no_such_profile", "not found"),
        ("fault=wheel_stuck", "not a pose fault"),
        ("speed=0", "speed=0 is out of range"),
    ],
)
def test_a_bad_row_is_refused_with_what_was_wrong(rows: str, message: str) -> None:
    with pytest.raises(RowSpecError, match=message) as err:
        parse_rows(rows, BASE)
    if rows:
        assert "row" in str(err.value) or "no rows" in str(err.value)


def test_the_fault_leg_needs_one_goal_after_the_row() -> None:
    check_spec(ImpairSpec(goals=5, fault=None))
    with pytest.raises(RowSpecError, match="one more is the fault's leg"):
        check_spec(ImpairSpec(goals=5, fault="pose_jump"))


def test_the_cli_refuses_a_bad_matrix_before_it_starts_anything(capsys) -> None:
    from services.cli import main

    assert main(["experiment", "impair", "--rows", "delay=10;loss=0.1", "--json"]) == ExitCode.BAD_INPUT
    error = json.loads(capsys.readouterr().out)["error"]
    assert error["code"] == "bad_input" and "loss needs udp" in error["message"], error
    assert main(["experiment", "impair", "--fault", "pose_jmp", "--json"]) == ExitCode.BAD_INPUT
    assert "not a pose fault" in json.loads(capsys.readouterr().out)["error"]["message"]


def test_the_link_names_what_the_row_does() -> None:
    spec = parse_row("udp,delay=10,jitter=5,loss=0.01", BASE)
    assert spec.link() == (
        "UDP relay on the compute links: delay 10 ms each way, + jitter uniform [0, 5) ms, "
        "loss 1 % per datagram (seed 0)"
    )
    assert parse_row("tcp", BASE).impairment() == "none"


@pytest.mark.integration
@pytest.mark.slow
def test_the_compute_links_over_lossy_udp_still_carry_the_control_loop(tmp_path: Path) -> None:
    """The stack with its compute services on Zenoh over UDP through the relay, 5 % loss once the sessions
    are open: the relay drops datagrams in both directions and the supervisor's commands still flow (the
    loop is 20 Hz; a lost frame is the next frame's to make up). The loss starts after the bring-up because
    Zenoh 1.10 never repeats a lost declaration (README "Zenoh over UDP"): lost then, it would make this
    test fail by chance, which is that finding, not this behaviour."""
    from services.experiments.chaos import Observer, bring_up
    from shared.bus import Bus, open_session

    spec = ImpairSpec(udp=True, loss=0.0, speed=2.0, goals=1, seed=0, out_dir=tmp_path)
    stack = ImpairedStack(_chaos_spec(spec), "udp-loss", udp=True)
    try:
        stack.start_one("router")
        with _relay_for(stack, spec) as relay:
            stack.compute_endpoint = f"udp/127.0.0.1:{relay.listen_port}"
            with open_session(stack.settings.bus) as session:
                bus = Bus(session, stack.settings.robot_id, "impair")
                obs = Observer(bus)
                bring_up(stack, obs, timeout_s=30.0, body=_body(spec))
                with obs.lock:
                    before = len(obs.commands)
                relay.set_loss(0.05)

                def flowing() -> bool:
                    with obs.lock:
                        return len(obs.commands) >= before + 60

                assert obs.wait(flowing, 15.0), f"{len(obs.commands)} commands heard (logs in {stack.dir})"
                stats = relay.stats()
                bus.close()
    finally:
        stack.stop()
    assert stats["mode"] == "udp"
    assert stats["up"]["lost"] > 0 and stats["down"]["lost"] > 0, stats
    assert stats["up"]["chunks"] > 20 * stats["up"]["lost"] * 0.5, "about 5 % of the datagrams lost"
    assert math.isfinite(stats["up"]["delay_p50_ms"])


class _FakeObserver:
    """The observer's two calls the fault watch uses: the last truth, and a bounded wait."""

    def __init__(self, truth: Truth) -> None:
        self.truth = truth

    def last_truth(self) -> Truth:
        return self.truth

    def wait(self, cond: Callable[[], bool], timeout_s: float, step_s: float = 0.01) -> bool:
        deadline = time.monotonic() + min(timeout_s, 1.0)
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(step_s)
        return cond()


class _FakeApi:
    """The mission service's API: a POSTed fault is applied at 10.0 s, the supervisor brakes at 10.15 s and
    the drive output is zero at 11.5 s (as heard on the bus); GET answers the service's own latency."""

    def __init__(self, track: _Goals, watch: _FaultWatch, accept: bool = True) -> None:
        self.track, self.watch, self.accept = track, watch, accept
        self.api = self
        self.posted: list[Any] = []

    def call(self, method: str, path: str, body: object = None, timeout_s: float = 5.0) -> tuple[int, Any]:
        if method == "GET":
            return 200, {"detection_latency_s": 0.15}
        self.posted.append(body)
        if not self.accept:
            return 409, {"detail": "no mission"}
        self.track.brakes.append((9.0, "pose_lost"))  # an earlier brake: not the fault's
        self.watch.events.append(
            FaultEvent(
                stamp_s=10.0, fault_id="f-1", kind=FaultKind.POSE_JUMP, action="applied", service="loc"
            )
        )
        self.track.brakes.append((10.15, "pose_jump"))
        now = time.monotonic()
        self.watch.drive += [(now, 10.5, 0.08), (now + 0.2, 11.5, 0.0)]
        return 201, {"id": "f-1"}


def test_the_fault_watch_times_the_brake_and_the_zero_drive_from_the_application() -> None:
    truth = Truth(stamp_s=9.95, x_m=0.0, y_m=5.0, theta_rad=0.0, v_mps=0.12, omega_radps=0.0)
    obs = _FakeObserver(truth)
    track, watch = _Goals(obs, [(0.0, 8.0)]), _FaultWatch()  # type: ignore[arg-type]
    api = _FakeApi(track, watch)
    spec = ImpairSpec(speed=1.0, fault="pose_jump")
    res = _inject(api, obs, track, watch, spec, "m-1")  # type: ignore[arg-type]
    assert api.posted == [
        {
            "kind": "pose_jump",
            "trigger": {"type": "now"},
            "mission_id": "m-1",
            "magnitude": 0.5,
            "duration_s": 0.25,
        }
    ]
    assert res.fault_id == "f-1" and res.notes == [], res
    assert (res.injected_robot_s, res.v_at_injection_mps, res.applied_robot_s) == (9.95, 0.12, 10.0)
    assert res.brake_reason == "pose_jump" and math.isclose(res.reaction_robot_s, 0.15)
    assert math.isclose(res.zero_drive_after_robot_s, 1.5) and 0.15 < res.zero_drive_after_wall_s < 1.0
    assert res.api_detection_latency_s == 0.15


def test_a_refused_fault_is_a_note_not_a_reaction() -> None:
    obs = _FakeObserver(Truth(stamp_s=1.0, x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=0.0, omega_radps=0.0))
    track, watch = _Goals(obs, [(0.0, 8.0)]), _FaultWatch()  # type: ignore[arg-type]
    res = _inject(_FakeApi(track, watch, accept=False), obs, track, watch, ImpairSpec(fault="pose_jump"), "m")  # type: ignore[arg-type]
    assert not math.isfinite(res.reaction_robot_s) and "refused" in res.notes[0], res
