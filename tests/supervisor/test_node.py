"""Supervisor and localization services over a real router; the test plays robot, planner and mission."""

from __future__ import annotations

import time

import pytest

from shared.bus import AliveSet, Inbox
from shared.keys import Topic
from shared.messages import (
    ActiveGoal,
    Clock,
    Command,
    Fault,
    FaultTrigger,
    GoalSpec,
    MissionGoal,
    Mode,
    Pose,
    Reference,
    SupervisorState,
    Transition,
    Truth,
)
from tests.conftest import settings_for

pytestmark = pytest.mark.integration


def collect(inbox: Inbox, kind, timeout_s: float = 5.0, until=None):
    out = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        item = inbox.get(0.1)
        if item is None:
            continue
        if isinstance(item.msg, kind):
            out.append(item.msg)
            if until is not None and until(item.msg):
                return out
    return out


def test_supervisor_gates_references_and_brakes_on_an_injected_pose_jump(router, services, make_bus) -> None:
    settings = settings_for(router)
    services("localization", settings)
    services("supervisor", settings)
    bus = make_bus(router, "planner")
    bus.declare_alive()
    actuator = make_bus(router, "actuator")
    actuator.declare_alive()
    alive = AliveSet()
    bus.watch_alive(alive.update)
    assert alive.wait_for("r1", {"localization", "supervisor"}, 20)
    poses, cmds, states, trans, goals = Inbox(), Inbox(), Inbox(), Inbox(), Inbox()
    bus.subscribe_into(poses, Topic.POSE)
    bus.subscribe_into(cmds, Topic.COMMAND)
    bus.subscribe_into(states, Topic.SUPERVISOR)
    bus.subscribe_into(trans, Topic.TRANSITION)
    bus.subscribe_into(goals, Topic.ACTIVE_GOAL)
    truth_pub, ref_pub = bus.publisher(Topic.TRUTH), bus.publisher(Topic.REFERENCE)
    assert collect(states, SupervisorState, 3.0), "the supervisor publishes its state while idle"
    bus.publisher(Topic.MISSION_GOAL).put(
        MissionGoal(stamp_s=0.0, mission_id="t1", goals=[GoalSpec(x=10.0, y=0.0)])
    )
    bus.publisher(Topic.FAULT).put(
        Fault(
            stamp_s=0.0,
            fault_id="j",
            kind="pose_jump",
            magnitude=0.5,
            trigger=FaultTrigger(type="at_time", at_s=1.0),
        )
    )
    goal = collect(goals, ActiveGoal, 5.0, until=lambda g: g.active)
    assert goal and goal[-1].goal_index == 0 and goal[-1].x_m == 10.0
    time.sleep(0.3)
    x = 0.0
    commands: list[Command] = []
    for k in range(40):  # 2 s of frames; the jump comes at 1.0 s
        t = round(k * 0.05, 6)
        truth_pub.put(Truth(stamp_s=t, seq=k, x_m=x, y_m=0.0, theta_rad=0.0, v_mps=0.2, omega_radps=0.0))
        pose = collect(poses, Pose, 5.0, until=lambda p, t=t: p.stamp_s == t)[-1]
        ref_pub.put(
            Reference(stamp_s=pose.stamp_s, v_mps=0.2, omega_radps=0.0, mission_id="t1", goal_index=0)
        )
        commands += collect(cmds, Command, 5.0, until=lambda c, t=t: c.stamp_s == t)
        x += 0.2 * 0.05
    by_stamp = {round(c.stamp_s, 6): c for c in commands}
    assert len(by_stamp) == 40, "one command per frame, stamped with the frame"
    assert by_stamp[0.95].mode == Mode.RUN and by_stamp[0.95].v_mps == pytest.approx(0.2)
    assert by_stamp[1.0].mode == Mode.BRAKE, "detected at the first faulty pose"
    assert by_stamp[1.05].v_mps == pytest.approx(0.2 - 0.1 * 0.05 * 2), "the paper's braking profile"
    t = collect(trans, Transition, 2.0, until=lambda m: m.to_mode == Mode.BRAKE)
    assert t[-1].reason == "pose_jump" and t[-1].stamp_s == pytest.approx(1.0)


def test_the_robots_clock_brakes_when_the_planner_disappears(router, services, make_bus) -> None:
    """With the planner gone no reference comes, so only the robot's clock can trigger the evaluation."""
    settings = settings_for(router)
    services("localization", settings)
    services("supervisor", settings)
    robot = make_bus(router, "robot")
    robot.declare_alive()
    make_bus(router, "actuator").declare_alive()
    planner = make_bus(router, "planner")
    token = planner.declare_alive()
    alive = AliveSet()
    robot.watch_alive(alive.update)
    assert alive.wait_for("r1", {"localization", "supervisor"}, 20)
    poses, cmds, trans, goals = Inbox(), Inbox(), Inbox(), Inbox()
    robot.subscribe_into(poses, Topic.POSE)
    robot.subscribe_into(cmds, Topic.COMMAND)
    robot.subscribe_into(trans, Topic.TRANSITION)
    robot.subscribe_into(goals, Topic.ACTIVE_GOAL)
    truth_pub, clock_pub = robot.publisher(Topic.TRUTH), robot.publisher(Topic.CLOCK)
    ref_pub = planner.publisher(Topic.REFERENCE)
    robot.publisher(Topic.MISSION_GOAL).put(
        MissionGoal(stamp_s=0.0, mission_id="t2", goals=[GoalSpec(x=10.0, y=0.0)])
    )
    assert collect(goals, ActiveGoal, 5.0, until=lambda g: g.active)
    for k in range(60):  # 3 s of frames; the planner goes away after 1 s
        t = round(k * 0.05, 6)
        if k == 20:
            token.undeclare()
            time.sleep(0.5)  # the token's removal reaches the supervisor
        truth = Truth(stamp_s=t, seq=k, x_m=0.01 * k, y_m=0.0, theta_rad=0.0, v_mps=0.2, omega_radps=0.0)
        truth_pub.put(truth)
        clock_pub.put(Clock(stamp_s=t, seq=k))
        collect(poses, Pose, 5.0, until=lambda p, t=t: p.stamp_s == t)
        if k < 20:
            ref_pub.put(Reference(stamp_s=t, v_mps=0.2, omega_radps=0.0, mission_id="t2", goal_index=0))
            assert collect(cmds, Command, 5.0, until=lambda c, t=t: c.stamp_s == t)
    got = collect(trans, Transition, 3.0, until=lambda m: m.to_mode == Mode.BRAKE)
    assert got and got[-1].to_mode == Mode.BRAKE and got[-1].reason == "process_lost", got
    assert got[-1].stamp_s == pytest.approx(1.0), "the first clock tick after the planner left"
    braking = [c for c in collect(cmds, Command, 1.0) if c.stamp_s >= 1.0]
    assert braking and all(c.mode == Mode.BRAKE for c in braking)
