"""The fault schedule: triggers now, at a robot time, on arrival at a goal; durations; clear."""

from __future__ import annotations

from shared.faults import FaultSchedule
from shared.messages import POSE_FAULTS, WHEEL_FAULTS, Fault, FaultKind, FaultTrigger


def fault(kind: str, fid: str = "f", **kw) -> Fault:
    return Fault(stamp_s=0.0, fault_id=fid, kind=kind, **kw)


def test_schedule_only_accepts_its_kinds() -> None:
    wheels = FaultSchedule(WHEEL_FAULTS)
    assert not wheels.add(fault("pose_jump", magnitude=1.0))
    assert wheels.add(fault("wheel_stuck", wheel=0))
    assert wheels.add(fault("clear"))
    poses = FaultSchedule(POSE_FAULTS)
    assert not poses.add(fault("wheel_stuck", wheel=0))


def test_triggers_fire_at_the_right_moment() -> None:
    s = FaultSchedule(POSE_FAULTS)
    s.add(fault("pose_jump", "now", magnitude=0.5))
    s.add(fault("pose_freeze", "time", trigger=FaultTrigger(type="at_time", at_s=2.0)))
    s.add(fault("pose_noise", "goal", magnitude=0.1, trigger=FaultTrigger(type="at_goal", goal_index=4)))
    applied, _ = s.update(0.0)
    assert [a.fault.fault_id for a in applied] == ["now"]
    assert s.update(1.95)[0] == []
    assert [a.fault.fault_id for a in s.update(2.0)[0]] == ["time"]
    s.goal_reached(3)
    assert s.update(2.5)[0] == []
    s.goal_reached(4)
    applied, _ = s.update(2.55)
    assert [a.fault.fault_id for a in applied] == ["goal"] and applied[0].applied_at_s == 2.55


def test_duration_expires_and_clear_removes_everything() -> None:
    s = FaultSchedule(POSE_FAULTS)
    s.add(fault("pose_noise", "short", magnitude=0.1, duration_s=1.0))
    s.add(fault("pose_freeze", "long"))
    s.update(0.0)
    assert {a.fault.fault_id for a in s.active} == {"short", "long"}
    _, cleared = s.update(1.0)
    assert [c.fault.fault_id for c in cleared] == ["short"]
    s.add(fault(FaultKind.CLEAR, "c"))
    _, cleared = s.update(1.1)
    assert [c.fault.fault_id for c in cleared] == ["long"] and s.active == []


def test_goal_triggers_count_only_goals_reached_after_arming_or_of_their_mission() -> None:
    s = FaultSchedule(POSE_FAULTS)
    s.goal_reached(1, "old")
    s.add(fault("pose_jump", "any", magnitude=0.5, trigger=FaultTrigger(type="at_goal", goal_index=1)))
    assert s.update(0.0)[0] == [], "a goal reached before arming must not fire the fault"
    s.add(fault("pose_freeze", "scoped", mission_id="m2", trigger=FaultTrigger(type="at_goal", goal_index=1)))
    s.goal_reached(1, "m1")
    assert [a.fault.fault_id for a in s.update(0.1)[0]] == ["any"]
    s.goal_reached(0, "m2")
    assert s.update(0.2)[0] == []
    s.goal_reached(1, "m2")
    assert [a.fault.fault_id for a in s.update(0.3)[0]] == ["scoped"]


def test_reporter_arms_applies_and_clears_with_events() -> None:
    from shared.faults import FaultReporter
    from shared.messages import FaultEvent, GoalEvent, Point

    sent: list[FaultEvent] = []

    class Collect:
        def put(self, msg: FaultEvent) -> None:
            sent.append(msg)

    rep = FaultReporter(Collect(), POSE_FAULTS, "localization")
    at_goal = FaultTrigger(type="at_goal", goal_index=0)
    jump = Fault(stamp_s=0.0, fault_id="j", kind="pose_jump", duration_s=0.1, trigger=at_goal)
    assert rep.take(jump) and rep.take(Fault(stamp_s=0.0, fault_id="w", kind="wheel_stuck", wheel=1))
    assert not rep.take(Point(x=0, y=0))  # type: ignore[arg-type]  # not a fault or goal event
    rep.update(1.0)
    assert rep.active == [], "at_goal: nothing before the goal"
    rep.take(GoalEvent(stamp_s=2.0, goal_index=0, goal=Point(x=1, y=1), final=Point(x=1, y=1), error_m=0.0))
    rep.update(2.05)
    rep.update(2.2)
    assert [(e.fault_id, e.action, e.service) for e in sent] == [
        ("j", "armed", "localization"),
        ("j", "applied", "localization"),
        ("j", "cleared", "localization"),
    ], "a wheel fault is not the localization's"
