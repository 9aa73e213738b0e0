"""The robot service over a real Zenoh router on 127.0.0.1, in both clock modes."""

from __future__ import annotations

import re
import time

import pytest

from shared.bus import AliveSet, Inbox
from shared.keys import Topic, key
from shared.messages import Clock, Fault, FaultEvent, Truth, WheelCmd, WheelState
from tests.conftest import settings_for

pytestmark = pytest.mark.integration


def wait_alive(bus, services: set[str], timeout_s: float = 20.0) -> None:
    alive = AliveSet()
    bus.watch_alive(alive.update)
    assert alive.wait_for("r1", services, timeout_s), f"{services} not alive after {timeout_s} s"


def drive(bus, inbox: Inbox, u, until_s: float, timeout_s: float = 30.0) -> list[WheelState]:
    """Act as a trivial controller: answer every wheel state with ``u`` until robot time ``until_s``."""
    pub = bus.publisher(Topic.WHEEL_CMD)
    states: list[WheelState] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        item = inbox.get(0.5)
        if item is None or not isinstance(item.msg, WheelState):
            continue
        states.append(item.msg)
        pub.put(WheelCmd(stamp_s=item.msg.stamp_s, u=list(u)))
        if item.msg.stamp_s >= until_s:
            return states
    raise AssertionError(
        f"robot time did not reach {until_s} s (got {states[-1].stamp_s if states else None})"
    )


def latest_truth(inbox: Inbox) -> Truth | None:
    truth = None
    while (item := inbox.get(0.0)) is not None:
        if isinstance(item.msg, Truth):
            truth = item.msg
    return truth


def test_robot_drives_in_realtime_mode(router, services, make_bus) -> None:
    services("robot", settings_for(router, clock={"mode": "realtime", "speed": 4.0}))
    bus = make_bus(router, "actuator")
    states, truths = Inbox(), Inbox()
    bus.subscribe_into(states, Topic.WHEEL_STATE)
    bus.subscribe_into(truths, Topic.TRUTH)
    wait_alive(bus, {"robot"})
    bus.declare_alive()
    t0 = time.monotonic()
    got = drive(bus, states, [0.06] * 4, until_s=4.0 + states_first_stamp(states))
    wall = time.monotonic() - t0
    truth = latest_truth(truths)
    assert truth is not None and truth.x_m > 0.3, f"robot did not move forward: {truth}"
    stamps = [s.stamp_s for s in got]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), "wheel state stamps must increase"
    assert min(b - a for a, b in zip(stamps, stamps[1:], strict=False)) == pytest.approx(0.01, abs=1e-6)
    robot_s = stamps[-1] - stamps[0]
    assert robot_s / wall == pytest.approx(4.0, rel=0.35), "realtime mode should follow the speed factor"
    assert not any(s.lockstep for s in got)


def states_first_stamp(inbox: Inbox, timeout_s: float = 10.0) -> float:
    item = inbox.get(timeout_s)
    assert item is not None, "no wheel state from the robot"
    return float(item.msg.stamp_s)


def test_lockstep_holds_time_until_the_controller_is_alive(router, services, make_bus) -> None:
    services("robot", settings_for(router, clock={"mode": "lockstep"}))
    bus = make_bus(router, "actuator")
    states = Inbox()
    bus.subscribe_into(states, Topic.WHEEL_STATE)
    wait_alive(bus, {"robot"})
    time.sleep(1.0)
    seen = []
    while (item := states.get(0.0)) is not None:
        seen.append(item.msg.stamp_s)
    assert all(s == 0.0 for s in seen), f"robot time ran without a controller: {seen[:5]}"
    clocks = Inbox()
    bus.subscribe_into(clocks, Topic.CLOCK)
    bus.declare_alive()
    got = drive(bus, states, [0.05] * 4, until_s=2.0)
    assert got[-1].lockstep and got[-1].stamp_s >= 2.0
    # The robot's clock: one message per camera frame (every 5th tick), stamped with the frame's time.
    time.sleep(0.2)
    ticks = []
    while (item := clocks.get(0.0)) is not None:
        assert isinstance(item.msg, Clock) and item.msg.lockstep
        ticks.append(item.msg)
    stamps = [c.stamp_s for c in ticks if c.stamp_s <= 2.0]
    assert stamps == pytest.approx([0.05 * k for k in range(len(stamps))]) and len(stamps) == 41
    assert [c.seq for c in ticks[: len(stamps)]] == list(range(len(stamps)))


def run_lockstep_once(router_endpoint: str, services, make_bus, seed: int, robot_id: str) -> list[bytes]:
    """One lockstep run of 3 s robot time with a state-dependent controller; the raw wheel-state bytes."""
    services("robot", settings_for(router_endpoint, clock={"mode": "lockstep"}, seed=seed, robot_id=robot_id))
    bus = make_bus(router_endpoint, "actuator", robot_id=robot_id)
    raw: list[bytes] = []
    bus.session.declare_subscriber(
        key(robot_id, Topic.WHEEL_STATE), lambda s: raw.append(s.payload.to_bytes())
    )
    inbox = Inbox()
    bus.subscribe_into(inbox, Topic.WHEEL_STATE)
    alive = AliveSet()
    bus.watch_alive(alive.update)
    assert alive.wait_for(robot_id, {"robot"}, 20.0)
    bus.declare_alive()
    # A command that depends on the measured state makes any nondeterminism visible.
    pub = bus.publisher(Topic.WHEEL_CMD)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        item = inbox.get(0.5)
        if item is None:
            continue
        speeds = item.msg.wheel_speed_mps
        u = [min(max(0.04 + 0.5 * (0.15 - v), -1.0), 1.0) for v in speeds]
        pub.put(WheelCmd(stamp_s=item.msg.stamp_s, u=u))
        if item.msg.stamp_s >= 3.0:
            break
    # The raw subscriber is a second subscriber: its callback for the last state may still be running.
    settle = time.monotonic() + 2.0
    while len(raw) < 301 and time.monotonic() < settle:
        time.sleep(0.01)
    # The epoch is the robot session's id (random per start, README "Fail safe"): the one field that must
    # differ between two runs. Everything else is compared byte for byte.
    return [re.sub(rb',"epoch":\d+', b"", payload) for payload in raw[:301]]


def test_lockstep_is_deterministic_across_processes(router, services, make_bus) -> None:
    """Two robot processes with the same seed, each driven over the router: byte-identical wheel states
    (but for the session epoch, which must differ)."""
    first = run_lockstep_once(router, services, make_bus, seed=11, robot_id="ra")
    second = run_lockstep_once(router, services, make_bus, seed=11, robot_id="rb")
    other = run_lockstep_once(router, services, make_bus, seed=12, robot_id="rc")
    assert len(first) == 301 and first == second
    assert first != other, "a different seed must change the sensor noise"


def test_watchdog_trips_when_the_controller_goes_quiet(router, services, make_bus) -> None:
    services("robot", settings_for(router, clock={"mode": "realtime", "speed": 2.0}))
    bus = make_bus(router, "actuator")
    states = Inbox()
    bus.subscribe_into(states, Topic.WHEEL_STATE)
    wait_alive(bus, {"robot"})
    start = states_first_stamp(states)
    drive(bus, states, [0.06] * 4, until_s=start + 1.0)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        item = states.get(0.5)
        if item is not None and item.msg.watchdog_tripped:
            break
    else:
        raise AssertionError("no watchdog trip after the commands stopped")


def test_malformed_commands_are_dropped_and_wheel_faults_apply(router, services, make_bus) -> None:
    services("robot", settings_for(router, clock={"mode": "realtime", "speed": 4.0}))
    bus = make_bus(router, "actuator")
    states, events = Inbox(), Inbox()
    bus.subscribe_into(states, Topic.WHEEL_STATE)
    bus.subscribe_into(events, Topic.FAULT_EVENT)
    wait_alive(bus, {"robot"})
    raw = bus.session.declare_publisher(key("r1", Topic.WHEEL_CMD))
    for junk in (b"garbage", b'{"stamp_s": 0, "u": [9, 9, 9, 9]}', b'{"u": [0.1]}'):
        raw.put(junk)
    start = states_first_stamp(states)
    bus.publisher(Topic.FAULT).put(Fault(stamp_s=0.0, fault_id="stuck-1", kind="wheel_stuck", wheel=3))
    got = drive(bus, states, [0.06] * 4, until_s=start + 3.0)
    assert abs(got[-1].wheel_speed_mps[3]) < 0.02, f"stuck wheel 3 turns: {got[-1].wheel_speed_mps}"
    assert min(got[-1].wheel_speed_mps[:3]) > 0.05, "the robot process should still be driving"
    actions = []
    while (item := events.get(0.2)) is not None:
        assert isinstance(item.msg, FaultEvent)
        actions.append((item.msg.fault_id, item.msg.action))
    assert ("stuck-1", "armed") in actions and ("stuck-1", "applied") in actions


def test_commands_that_answer_no_recent_state_are_not_applied(router, services, make_bus) -> None:
    """Far-future, stale and off-grid wheel commands neither move the wheels nor feed the watchdog."""
    services("robot", settings_for(router, clock={"mode": "realtime", "speed": 2.0}))
    bus = make_bus(router, "actuator")
    states = Inbox()
    bus.subscribe_into(states, Topic.WHEEL_STATE)
    wait_alive(bus, {"robot"})
    start = states_first_stamp(states)
    pub = bus.publisher(Topic.WHEEL_CMD)
    tripped = False
    got: list[WheelState] = []
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        item = states.get(0.5)
        if item is None:
            continue
        got.append(item.msg)
        t = item.msg.stamp_s
        # Every state is "answered" only by bogus stamps, with full drive.
        for bogus in (1.0e6, max(0.0, t - 5.0), t + 0.005, t + 0.5):
            pub.put(WheelCmd(stamp_s=bogus, u=[1.0] * 4))
        tripped = tripped or item.msg.watchdog_tripped
        if t >= start + 2.0:
            break
    assert tripped, "the watchdog must trip: no applied command"
    assert max(abs(v) for v in got[-1].wheel_speed_mps) < 0.02, f"wheels moved: {got[-1].wheel_speed_mps}"
    assert got[-1].epoch != 0, "the robot announces its session"
