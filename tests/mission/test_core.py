"""The mission state machine (services/mission/core.py) and its SQLite persistence, without processes."""

from __future__ import annotations

import math
import sqlite3

import pytest

from services.mission.core import (
    GoalRecord,
    GoalState,
    MissionRecord,
    MissionState,
    apply_goal_event,
    apply_state,
    apply_transition,
    settle,
)
from services.mission.db import MIGRATIONS, Database, FaultRow
from shared.messages import ActiveGoal, GoalEvent, GoalStatus, Mode, Point, SupervisorState, Transition

MID = "m-test"


def mission(n: int = 3) -> MissionRecord:
    return MissionRecord(
        id=MID,
        robot_id="r1",
        goals=[GoalRecord(i, float(i), float(i)) for i in range(n)],
        safe_site=GoalRecord(-1, 0.0, 0.0),
        created_at="2026-01-01T00:00:00+00:00",
    )


def tr(reason: str, to: Mode = Mode.RUN, mission_id: str = MID, frm: Mode = Mode.RUN, stamp: float = 1.0):
    return Transition(stamp_s=stamp, from_mode=frm, to_mode=to, reason=reason, mission_id=mission_id)


def st(
    mode: Mode, reason: str, goal_index: int = 0, active: bool = True, safe: bool = False, **kw
) -> SupervisorState:
    ag = ActiveGoal(
        stamp_s=1.0,
        active=active,
        mission_id=kw.get("mission_id", MID),
        goal_index=goal_index,
        is_safe_site=safe,
    )
    return SupervisorState(
        stamp_s=kw.get("stamp", 1.0),
        mode=mode,
        reason=reason,
        rho=0.1,
        E_m=0.2,
        O_m=2.0,
        latched=kw.get("latched", False),
        mission_id=kw.get("mission_id", MID),
        goal_index=goal_index,
        active_goal=ag,
    )


# (start state, transition, expected state) for every row of the table in core.py's docstring.
TRANSITION_TABLE = [
    (MissionState.PENDING, tr("mission_loaded"), MissionState.RUNNING),
    (MissionState.PENDING, tr("mission_goal_rejected"), MissionState.REJECTED),
    (MissionState.RUNNING, tr("pose_jump", Mode.BRAKE), MissionState.BRAKING),
    (MissionState.RUNNING, tr("safety_boundary", Mode.BRAKE), MissionState.BRAKING),
    (MissionState.RETURNING, tr("pose_lost", Mode.BRAKE, frm=Mode.SAFE_RETURN), MissionState.BRAKING),
    (MissionState.BRAKING, tr("braked_to_rest", Mode.SAFE_RETURN, frm=Mode.BRAKE), MissionState.RETURNING),
    (MissionState.BRAKING, tr("holding", Mode.BRAKE, frm=Mode.BRAKE), MissionState.AWAITING_ACK),
    (MissionState.RETURNING, tr("safe_site_reached", Mode.SAFE_RETURN), MissionState.AWAITING_ACK),
    (MissionState.AWAITING_ACK, tr("acknowledged", Mode.RUN), MissionState.RUNNING),
    (MissionState.RUNNING, tr("mission_complete"), MissionState.COMPLETED),
    (MissionState.RUNNING, tr("cancelled", Mode.BRAKE), MissionState.CANCELLING),
    (MissionState.CANCELLING, tr("cancelled", Mode.RUN, mission_id=""), MissionState.CANCELLED),
    (MissionState.AWAITING_ACK, tr("cancelled", Mode.RUN), MissionState.CANCELLED),
    (MissionState.RUNNING, tr("rho_warn", Mode.WARNING), MissionState.RUNNING),
    (MissionState.AWAITING_ACK, tr("acknowledge_rejected", Mode.SAFE_RETURN), MissionState.AWAITING_ACK),
]


@pytest.mark.parametrize(
    ("start", "t", "expected"), TRANSITION_TABLE, ids=lambda v: getattr(v, "reason", str(v))
)
def test_transition_moves_the_mission(start: MissionState, t: Transition, expected: MissionState) -> None:
    m = mission()
    m.state = start
    apply_transition(m, t, current=True)
    assert m.state == expected, f"{start.value} + {t.reason} -> {m.state.value}, expected {expected.value}"
    if expected in (MissionState.COMPLETED, MissionState.CANCELLED, MissionState.REJECTED):
        assert m.ended_s == t.stamp_s, "an ended mission records its end time"


def test_transitions_of_other_missions_and_ended_missions_change_nothing() -> None:
    m = mission()
    assert not apply_transition(m, tr("mission_loaded", mission_id="m-other"), current=True)
    assert m.state == MissionState.PENDING
    m.state = MissionState.COMPLETED
    assert not apply_transition(m, tr("pose_jump", Mode.BRAKE), current=True)
    assert m.state == MissionState.COMPLETED
    m2 = mission()
    m2.state = MissionState.CANCELLING
    assert not apply_transition(m2, tr("cancelled", mission_id=""), current=False), (
        "id-less: only the live one"
    )


def test_goal_events_record_results_and_rmse_includes_the_safe_site() -> None:
    m = mission(3)
    finals = {0: (0.03, 0.0), 1: (1.0, 1.04)}
    for i, (x, y) in finals.items():
        err = math.hypot(x - i, y - i)
        apply_goal_event(
            m,
            GoalEvent(
                stamp_s=2.0 + i,
                mission_id=MID,
                goal_index=i,
                goal=Point(x=i, y=i),
                final=Point(x=x, y=y),
                error_m=err,
            ),
        )
    apply_goal_event(
        m,
        GoalEvent(
            stamp_s=9.0,
            mission_id=MID,
            goal_index=2,
            goal=Point(x=2, y=2),
            final=Point(x=1.0, y=1.5),
            error_m=1.1,
            status=GoalStatus.ABORTED,
        ),
    )
    apply_goal_event(
        m,
        GoalEvent(
            stamp_s=20.0,
            mission_id=MID,
            goal_index=-1,
            is_safe_site=True,
            goal=Point(x=0, y=0),
            final=Point(x=0.0, y=-0.05),
            error_m=0.05,
        ),
    )
    assert [g.state for g in m.goals] == [GoalState.REACHED, GoalState.REACHED, GoalState.ABORTED]
    assert m.safe_site.state == GoalState.REACHED and m.safe_site.final == (0.0, -0.05)
    expected = math.sqrt((0.03**2 + 0.04**2 + 0.05**2) / 3)
    assert m.rmse_m() == pytest.approx(expected), (
        "RMSE over reached goals and the safe site, not the aborted one"
    )


def test_the_rmse_of_the_papers_asphalt_table() -> None:
    targets = [(-3, 6), (3, 9), (-3, 12), (3, 15), (-3, 18), (0, 0)]
    finals = [
        (-2.977, 5.973),
        (2.971, 8.985),
        (-2.961, 11.989),
        (2.974, 14.987),
        (-2.965, 17.997),
        (0.0, -0.001),
    ]
    m = mission(5)
    m.goals = [GoalRecord(i, float(x), float(y)) for i, (x, y) in enumerate(targets[:5])]
    for i, ((gx, gy), (fx, fy)) in enumerate(zip(targets, finals, strict=True)):
        idx = -1 if i == 5 else i
        apply_goal_event(
            m,
            GoalEvent(
                stamp_s=float(i),
                mission_id=MID,
                goal_index=idx,
                is_safe_site=idx == -1,
                goal=Point(x=gx, y=gy),
                final=Point(x=fx, y=fy),
                error_m=math.hypot(fx - gx, fy - gy),
            ),
        )
    assert m.rmse_m() == pytest.approx(0.0317, abs=5e-4)


def test_supervisor_state_reconciles_a_mission_whose_transitions_were_missed() -> None:
    m = mission(3)
    m.state = MissionState.RUNNING
    cases = [
        (st(Mode.RUN, "rho_ok", 1), MissionState.RUNNING),
        (st(Mode.BRAKE, "pose_jump", 1, active=False, latched=True), MissionState.BRAKING),
        (st(Mode.SAFE_RETURN, "braked_to_rest", -1, safe=True, latched=True), MissionState.RETURNING),
        (
            st(Mode.SAFE_RETURN, "safe_site_reached", -1, active=False, safe=True, latched=True),
            MissionState.AWAITING_ACK,
        ),
        (st(Mode.RUN, "acknowledged", 2), MissionState.RUNNING),
        (st(Mode.RUN, "mission_complete", -1, active=False), MissionState.COMPLETED),
    ]
    for s, expected in cases:
        apply_state(m, s, now_wall=0.0, pose=(0.02, -0.01))
        assert m.state == expected, (
            f"state {s.mode.value}/{s.reason} -> {m.state.value}, expected {expected.value}"
        )
    assert m.goals[1].state == GoalState.ACTIVE, "goal 1 was seen active; its end event was missed"
    assert m.safe_site.state == GoalState.REACHED and m.safe_site.final == (0.02, -0.01)


def test_goals_before_the_active_one_without_events_become_unknown_after_a_grace() -> None:
    m = mission(3)
    m.state = MissionState.RUNNING
    apply_state(m, st(Mode.RUN, "mission_loaded", 2), now_wall=100.0)
    assert m.goals[0].state == GoalState.PENDING, "a late goal event may still come"
    apply_state(m, st(Mode.RUN, "mission_loaded", 2), now_wall=101.5)
    assert [g.state for g in m.goals[:2]] == [GoalState.UNKNOWN, GoalState.UNKNOWN]
    apply_goal_event(
        m,
        GoalEvent(
            stamp_s=3.0,
            mission_id=MID,
            goal_index=0,
            goal=Point(x=0, y=0),
            final=Point(x=0.01, y=0),
            error_m=0.01,
        ),
    )
    assert m.goals[0].state == GoalState.REACHED, "an event wins over unknown"


@pytest.mark.parametrize(
    ("s", "expected", "reason"),
    [
        (st(Mode.RUN, "cancelled", -1, active=False, mission_id=""), MissionState.CANCELLED, "cancelled"),
        (
            st(Mode.RUN, "idle", -1, active=False, mission_id=""),
            MissionState.FAILED,
            "supervisor_lost_mission",
        ),
        (st(Mode.RUN, "mission_loaded", 0, mission_id="m-else"), MissionState.CANCELLED, "superseded"),
    ],
)
def test_a_mission_the_supervisor_no_longer_runs_ends(s, expected: MissionState, reason: str) -> None:
    m = mission()
    m.state = MissionState.RUNNING
    assert apply_state(m, s, now_wall=0.0)
    assert (m.state, m.reason) == (expected, reason)


def test_a_pending_mission_waits_for_the_supervisor_to_pick_it_up() -> None:
    m = mission()
    assert not apply_state(
        m, st(Mode.RUN, "mission_complete", -1, active=False, mission_id="m-previous"), 0.0
    )
    assert m.state == MissionState.PENDING


def test_database_round_trips_a_mission_and_survives_reopening(tmp_path) -> None:
    path = tmp_path / "m.sqlite3"
    db = Database(path)
    m = mission(2)
    m.state = MissionState.RUNNING
    m.goals[0].end(GoalState.REACHED, (0.01, 0.02), 0.022, 4.0)
    db.save_mission(m)
    with db.transaction() as conn:
        db.add_fault(
            conn,
            FaultRow(
                "f-1",
                "r1",
                MID,
                "pose_jump",
                None,
                0.5,
                0.25,
                {"type": "now"},
                {"type": "now"},
                "2026-01-01T00:00:01+00:00",
                1.0,
                0,
            ),
        )
    db.close()
    db = Database(path)
    assert db.schema_version() == len(MIGRATIONS)
    got = db.get_mission(MID)
    assert got is not None and got.state == MissionState.RUNNING
    assert got.goals[0].state == GoalState.REACHED and got.goals[0].final == (0.01, 0.02)
    assert got.fault_ids == ["f-1"]
    assert [x.id for x in db.live_missions("r1")] == [MID]
    db.close()


def test_a_failed_transaction_stores_nothing(tmp_path) -> None:
    db = Database(tmp_path / "m.sqlite3")
    with pytest.raises(RuntimeError), db.transaction() as conn:
        db.save_mission(mission(), conn)
        raise RuntimeError("the bus refused the message")
    assert db.get_mission(MID) is None
    db.close()


def test_a_database_newer_than_the_code_is_refused(tmp_path) -> None:
    path = tmp_path / "m.sqlite3"
    Database(path).close()
    with sqlite3.connect(path) as conn:
        conn.execute("INSERT INTO schema_version (version) VALUES (?)", (len(MIGRATIONS) + 1,))
    from services.mission.db import DatabaseError

    with pytest.raises(DatabaseError, match="newer"):
        Database(path)


def test_an_ended_mission_settles_goals_without_events_after_a_grace() -> None:
    done = mission(3)
    done.state, done.ended_wall = MissionState.COMPLETED, 10.0
    done.goals[0].end(GoalState.REACHED, (0.0, 0.0), 0.0, 1.0)
    done.goals[1].state = GoalState.ACTIVE
    assert not settle(done, 10.5), "a late goal event may still come"
    assert settle(done, 11.5)
    assert [g.state for g in done.goals] == [GoalState.REACHED, GoalState.UNKNOWN, GoalState.UNKNOWN]
    cancelled = mission(3)
    cancelled.state, cancelled.ended_wall, cancelled.ended_s = MissionState.CANCELLED, 10.0, 7.0
    cancelled.goals[1].state = GoalState.ACTIVE
    assert settle(cancelled, 12.0, pose=(1.0, 0.5))
    g = cancelled.goals[1]
    assert (g.state, g.final, g.ended_s) == (GoalState.ABORTED, (1.0, 0.5), 7.0)
    assert g.error_m == pytest.approx(0.5)
    assert cancelled.goals[2].state == GoalState.PENDING, "a goal never started stays pending"
