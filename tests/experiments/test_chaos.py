"""The quick cases of the chaos campaign (README "Fail safe"): the long matrix is `goalreach chaos`."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from services.experiments import chaos
from services.experiments.chaos import ChaosSpec, run_kill, run_stamps
from shared.bus import Bus, open_session

pytestmark = [pytest.mark.integration, pytest.mark.slow]

# The bound: braking distance v^2 / (2 a_v^b) plus one T_s of travel at the planner's top speed.
TOP_SPEED_BOUND_M = 0.25**2 / (2 * 0.1) + 0.25 * 0.05


ENDED = {"completed", "cancelled", "rejected", "failed"}


class _SharedStack(chaos.Stack):
    """One stack for the three scenarios (a bring-up is most of a scenario's wall time): a process that is
    still running is not started again, and a scenario's own stop leaves the stack to the fixture."""

    def start_one(self, name: str) -> None:
        proc = self.procs.get(name)
        if proc is None or proc.poll() is not None:
            super().start_one(name)

    def stop(self) -> None:
        pass


@pytest.fixture(scope="module")
def shared_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_SharedStack]:
    spec = ChaosSpec(seed=3, speed=2.0, out_dir=tmp_path_factory.mktemp("chaos"), kill_window_s=(6.0, 9.0))
    stack = _SharedStack(spec, "shared")
    try:
        yield stack
    finally:
        stack.group.stop()


def _end_missions(stack: chaos.Stack, timeout_s: float = 60.0) -> None:
    """Cancel what the scenario before left running (the API takes one mission at a time) and wait until
    the robot is at rest, so that the next scenario's "driving" can only be its own mission's."""
    deadline = time.monotonic() + timeout_s
    status, answer, live = 0, None, None
    while live != [] and time.monotonic() < deadline:
        status, answer = stack.api.call("GET", "/api/v1/missions")
        live = [m for m in answer["data"] if m["state"] not in ENDED] if status == 200 else None
        for m in live or []:
            stack.api.call("POST", f"/api/v1/missions/{m['id']}/cancel")
        if live != []:
            time.sleep(0.5)
    assert live == [], f"the last scenario's mission never ended ({status}: {answer})"
    with open_session(stack.settings.bus) as session:
        bus = Bus(session, stack.settings.robot_id, "chaos")
        obs = chaos.Observer(bus)
        obs.wait(lambda: obs.last_truth() is not None, 10.0)
        last = obs.last_truth()
        assert last is not None, "no truth heard"
        t0 = last.stamp_s

        def rested() -> bool:
            with obs.lock:
                return chaos._rest_time(obs.truth, t0) is not None  # the scenarios' own "at rest"

        at_rest = obs.wait(rested, max(1.0, deadline - time.monotonic()))
        bus.close()
    assert at_rest, "the robot never came to rest after the cancel"


@pytest.fixture
def stack(shared_stack: _SharedStack, monkeypatch: pytest.MonkeyPatch) -> _SharedStack:
    """The shared stack as a fresh one is to a scenario: no mission yet (the scenario submits its own and
    waits for the robot to drive it), empty logs (the services append, so they log from here on), and the
    scenario's own ``Stack(...)`` is this one."""
    if shared_stack.procs:
        _end_missions(shared_stack)
        for path in shared_stack.dir.glob("*.log"):
            path.write_bytes(b"")
    monkeypatch.setattr(chaos, "Stack", lambda spec, name: shared_stack)
    return shared_stack


@pytest.mark.parametrize("target", ["supervisor", "actuator"])
def test_killing_the_gate_or_the_drive_controller_stops_the_robot_and_the_mission_resumes(
    target: str, stack: _SharedStack
) -> None:
    res = run_kill(stack.spec, target, np.random.default_rng(3))
    assert not res.notes, res.notes
    assert res.v_kill_mps > 0.1, "killed while driving"
    assert res.distance_m <= TOP_SPEED_BOUND_M, f"travelled {res.distance_m:.3f} m after the kill"
    assert res.rest_after_s < 15.0, "at rest in robot time"
    assert res.zero_drive_after_s < 15.0
    assert res.latched and res.acknowledged and res.resumed, res
    assert res.mission_kept


def test_forged_stamps_on_every_stream_neither_silence_nor_brake(stack: _SharedStack) -> None:
    res = run_stamps(stack.spec)
    assert res.commands_after_per_s >= 0.8 * res.commands_before_per_s > 0, res
    assert res.brakes == 0 and res.moving_after, res
    # The forgeries carry well-formed origins, so they reach the consumers' stamp checks and are refused
    # there (not at the bus's door as unsourced); the logs hold only this scenario's lines.
    assert {"supervisor", "actuator", "localization"} <= set(res.rejected), res.rejected


def test_the_cli_knows_the_campaigns_kill_targets() -> None:
    # The CLI repeats them so that building its parser imports nothing heavy.
    from services.experiments import chaos, cli

    assert cli.KILL_TARGETS == chaos.KILL_TARGETS and cli.DEFAULT_KILLS == chaos.DEFAULT_KILLS
    assert "camera" not in chaos.ChaosSpec().kills, "the stand-in stack has no camera"
