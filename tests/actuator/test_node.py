"""The actuator service over a real Zenoh router, with the robot service and a fake supervisor."""

from __future__ import annotations

import time

import numpy as np
import pytest

from shared.bus import AliveSet, Inbox
from shared.geometry import body_to_sides
from shared.keys import Topic
from shared.messages import Command, Telemetry, WheelCmd, WheelState
from tests.conftest import settings_for

pytestmark = pytest.mark.integration
TRACK_M = 1.80


def reference(t_s: float) -> tuple[float, float]:
    """The fake supervisor's command: drive and turn gently, then slow down at 4 s."""
    return (0.2, 0.05) if t_s < 4.0 else (0.1, 0.0)


def drive_with_fake_supervisor(router: str, services, make_bus, clock: dict, until_s: float = 7.0):
    settings = settings_for(router, clock=clock, terrain="asphalt", seed=3)
    services("robot", settings)
    services("actuator", settings)
    bus = make_bus(router, "supervisor")
    states, cmds, telemetry = Inbox(), Inbox(), Inbox()
    bus.subscribe_into(states, Topic.WHEEL_STATE)
    bus.subscribe_into(cmds, Topic.WHEEL_CMD)
    bus.subscribe_into(telemetry, Topic.TELEMETRY)
    alive = AliveSet()
    bus.watch_alive(alive.update)
    assert alive.wait_for("r1", {"robot", "actuator"}, 30.0), "robot and actuator did not come up"
    bus.declare_alive()
    pub = bus.publisher(Topic.COMMAND)
    seen: list[WheelState] = []
    last_frame = -1
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        item = states.get(0.5)
        if item is None:
            continue
        state = item.msg
        assert isinstance(state, WheelState)
        seen.append(state)
        frame = round(state.stamp_s / 0.05)
        if abs(state.stamp_s - frame * 0.05) < 1e-6 and frame > last_frame:
            last_frame = frame
            v, w = reference(state.stamp_s)
            pub.put(Command(stamp_s=state.stamp_s, v_mps=v, omega_radps=w, E_m=1.0, O_m=5.0))
        if state.stamp_s >= until_s:
            break
    else:
        raise AssertionError(f"robot time did not reach {until_s} s")
    time.sleep(0.3)
    answers: list[WheelCmd] = []
    while (got := cmds.get(0.0)) is not None:
        assert isinstance(got.msg, WheelCmd)
        answers.append(got.msg)
    summaries = []
    while (got := telemetry.get(0.0)) is not None:
        assert isinstance(got.msg, Telemetry)
        summaries.append(got.msg)
    return seen, answers, summaries


def check_tracking(seen: list[WheelState], answers: list[WheelCmd], summaries: list[Telemetry]) -> None:
    by_stamp = {round(a.stamp_s, 6): a for a in answers}
    answered = [s for s in seen if round(s.stamp_s, 6) in by_stamp]
    assert len(answered) >= 0.9 * len(seen), "most wheel states should have their wheel command"
    assert all(a.telemetry is not None for a in answers)
    # Before the turn ends (3-4 s) and after the slow-down settles (6-7 s), the wheels track their sides.
    for (t0, t1), (v, w) in (((3.0, 4.0), (0.2, 0.05)), ((6.0, 7.0), (0.1, 0.0))):
        window = np.array([s.wheel_speed_mps for s in seen if t0 <= s.stamp_s < t1])
        left, right = body_to_sides(v, w, TRACK_M)
        side = [window[:, [0, 2]].mean(), window[:, [1, 3]].mean()]
        assert side == pytest.approx([left, right], abs=0.012), f"{t0}-{t1} s: sides {side}"
    assert 0.15 * len(seen) < len(summaries) < 0.25 * len(seen), "telemetry every 5th tick"


def test_actuator_tracks_in_lockstep_and_waits_for_the_frames_command(router, services, make_bus) -> None:
    seen, answers, summaries = drive_with_fake_supervisor(router, services, make_bus, {"mode": "lockstep"})
    check_tracking(seen, answers, summaries)
    stamps = [s.stamp_s for s in seen]
    assert np.allclose(np.diff(stamps), 0.01), "lockstep: no tick skipped"
    assert len({round(a.stamp_s, 6) for a in answers}) == len(answers), "one wheel command per wheel state"
    # The command for the frame at 4.0 s is the one applied at 4.0 s: the actuator waited for it.
    at4 = next(a for a in answers if abs(a.stamp_s - 4.0) < 1e-6)
    assert at4.telemetry is not None and at4.telemetry.v_d_mps == pytest.approx([0.1] * 4)
    before = next(a for a in answers if abs(a.stamp_s - 3.99) < 1e-6)
    assert before.telemetry is not None and before.telemetry.v_d_mps[1] == pytest.approx(0.2 + 0.05 * 0.9)


def test_actuator_tracks_in_realtime_mode(router, services, make_bus) -> None:
    clock = {"mode": "realtime", "speed": 4.0}
    seen, answers, summaries = drive_with_fake_supervisor(router, services, make_bus, clock)
    check_tracking(seen, answers, summaries)
    assert not any(s.lockstep for s in seen)


def test_a_tripped_robot_watchdog_makes_the_actuator_forget_what_it_applied(router, make_bus) -> None:
    """After a gap in the wheel states (a router restart), the first state says the robot's watchdog stopped
    the drives: the actuator must not ramp its bounded brake down from what it applied before the gap
    (that drove the stopped robot back up to 0.12 m/s in the four-host router restart)."""
    from services.actuator.__main__ import ARTIFACTS
    from services.actuator.core import ActuatorCore
    from services.actuator.ffmap import load_maps
    from services.actuator.node import ActuatorNode
    from shared.bus import Received
    from shared.messages import Mode
    from shared.params import load_params

    node = ActuatorNode(
        make_bus(router, "actuator"), settings_for(router), ActuatorCore(load_params(), load_maps(ARTIFACTS))
    )

    def state(t: float, tripped: bool = False) -> Received:
        return Received(
            Topic.WHEEL_STATE,
            "r1",
            WheelState(
                stamp_s=t,
                seq=round(t * 100),
                wheel_speed_mps=[0.1] * 4,
                drive_pressure_pa=[0.0] * 4,
                watchdog_tripped=tripped,
                epoch=1,
            ),
        )

    with node._lock:
        node.handle(
            Received(Topic.COMMAND, "r1", Command(stamp_s=1.0, v_mps=0.1, omega_radps=0.12, E_m=1.0, O_m=5.0))
        )
        for k in range(5):
            node.handle(state(1.0 + 0.01 * k))
        assert node.guard.applied == (0.1, 0.12)
        # Half a second without wheel states, then the robot reports its watchdog; the supervisor brakes.
        time.sleep(0.6)  # robot time may not run ahead of the wall clock
        node.handle(
            Received(
                Topic.COMMAND,
                "r1",
                Command(stamp_s=1.5, v_mps=0.09, omega_radps=0.11, E_m=1.0, O_m=5.0, mode=Mode.BRAKE),
            )
        )
        node.handle(state(1.5, tripped=True))
    assert node.stats.watchdog_resets == 1
    assert node.guard.applied in (None, (0.0, 0.0)), "nothing applied: hold still"
    assert node.core.v_d.tolist() == [0.0] * 4, "no wheel is asked to move"
