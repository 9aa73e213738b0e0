"""Records of the bridge and the database turned into the API's ``...Public`` schemas."""

from __future__ import annotations

from services.mission.bridge import REACTION_WINDOW_S, Bridge
from services.mission.core import GoalRecord, GoalState, MissionRecord
from services.mission.db import FaultRow, SampleRow, TransitionRow
from services.mission.schemas import (
    ActiveGoalPublic,
    CirclePublic,
    FaultEventPublic,
    FaultPublic,
    FaultState,
    GoalPublic,
    MissionPublic,
    PointPublic,
    SamplePublic,
    SupervisorPublic,
    TransitionPublic,
)
from shared.messages import FaultKind, Mode


def goal_public(g: GoalRecord) -> GoalPublic:
    return GoalPublic(
        index=g.index,
        x=g.x,
        y=g.y,
        on_failure=g.on_failure,
        goal_tol_m=g.goal_tol_m,
        heading_rad=g.heading_rad,
        state=g.state,
        final=PointPublic(x=g.final[0], y=g.final[1]) if g.final else None,
        error_m=g.error_m,
        started_s=g.started_s,
        ended_s=g.ended_s,
    )


def mission_public(m: MissionRecord) -> MissionPublic:
    return MissionPublic(
        id=m.id,
        robot_id=m.robot_id,
        name=m.name,
        state=m.state,
        reason=m.reason,
        detail=m.detail,
        goal_tol_m=m.goal_tol_m,
        on_failure=m.on_failure,
        planner=m.planner,
        created_at=m.created_at,
        created_s=m.created_s,
        started_s=m.started_s,
        ended_s=m.ended_s,
        goals=[goal_public(g) for g in m.goals],
        safe_site=goal_public(m.safe_site),
        goals_reached=sum(g.state == GoalState.REACHED for g in m.goals),
        rmse_m=m.rmse_m(),
        fault_ids=list(m.fault_ids),
    )


def sample_public(r: SampleRow) -> SamplePublic:
    return SamplePublic(
        t=r.robot_s,
        x=r.x,
        y=r.y,
        theta=r.theta,
        v_ref=r.v_ref,
        omega_ref=r.omega_ref,
        v_cmd=r.v_cmd,
        omega_cmd=r.omega_cmd,
        v_meas=r.v_meas,
        omega_meas=r.omega_meas,
        wheel_speed_mps=list(r.wheel_speed_mps) if r.wheel_speed_mps is not None else None,
        u=list(r.u) if r.u is not None else None,
        mode=Mode(r.mode) if r.mode is not None else None,
        rho=r.rho,
        E=r.E,
        O=r.O,
        circle_x=r.circle_x,
        circle_y=r.circle_y,
    )


def transition_public(t: TransitionRow) -> TransitionPublic:
    return TransitionPublic(
        id=t.id,
        robot_id=t.robot_id,
        stamp_s=t.stamp_s,
        from_mode=Mode(t.from_mode),
        to_mode=Mode(t.to_mode),
        reason=t.reason,
        detail=t.detail,
        mission_id=t.mission_id,
        goal_index=t.goal_index,
        received_at=t.received_at,
    )


def fault_public(f: FaultRow, bridge: Bridge) -> FaultPublic:
    applied = [e.stamp_s for e in f.events if e.action == "applied"]
    cleared = [e.stamp_s for e in f.events if e.action == "cleared"]
    actions = {e.action for e in f.events}
    state: FaultState = "sent"
    for candidate in ("armed", "applied", "cleared"):
        if candidate in actions:
            state = candidate
    applied_s = min(applied) if applied else None
    reaction = bridge.reaction_to(f, applied_s, REACTION_WINDOW_S) if applied_s is not None else []
    brake = next((t for t in reaction if t.to_mode == Mode.BRAKE.value), None)
    return FaultPublic(
        id=f.id,
        robot_id=f.robot_id,
        mission_id=f.mission_id,
        kind=FaultKind(f.kind),
        wheel=f.wheel,
        magnitude=f.magnitude,
        duration_s=f.duration_s,
        trigger=f.trigger,
        bus_trigger=f.bus_trigger,
        created_at=f.created_at,
        created_s=f.created_s,
        state=state,
        applied_s=applied_s,
        cleared_s=max(cleared) if cleared else None,
        events=[
            FaultEventPublic(service=e.service, action=e.action, stamp_s=e.stamp_s, received_at=e.received_at)
            for e in f.events
        ],
        supervisor_reaction=[transition_public(t) for t in reaction],
        detected=brake is not None,
        detection_latency_s=(brake.stamp_s - applied_s)
        if brake is not None and applied_s is not None
        else None,
    )


def supervisor_public(bridge: Bridge) -> SupervisorPublic | None:
    got = bridge.view.supervisor_state()
    if got is None:
        return None
    s, age = got
    ag = s.active_goal
    circle = bridge.view.safety_circle()
    return SupervisorPublic(
        mode=s.mode,
        reason=s.reason,
        rho=s.rho,
        rho_warn=s.rho_warn,
        E=s.E_m,
        O=s.O_m,
        latched=s.latched,
        mission_id=s.mission_id,
        goal_index=s.goal_index,
        goals_done=s.goals_done,
        active_goal=ActiveGoalPublic(
            active=ag.active,
            mission_id=ag.mission_id,
            goal_index=ag.goal_index,
            x=ag.x_m,
            y=ag.y_m,
            goal_tol_m=ag.goal_tol_m,
            is_safe_site=ag.is_safe_site,
            attempt=ag.attempt,
            planner=ag.planner,
        )
        if ag is not None
        else None,
        safety_circle=CirclePublic(x=circle[0], y=circle[1], r=circle[2]) if circle else None,
        stamp_s=s.stamp_s,
        age_s=age,
    )
