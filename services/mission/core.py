"""The mission state machine, pure: what the supervisor's messages mean for one mission and its goals.

The supervisor executes the whole goal sequence of a mission itself (services/supervisor/core.py); this
module only follows it, from three kinds of bus messages, and never moves the robot:

- ``Transition``: one per supervisor mode change or operator event, with a reason code;
- ``GoalEvent``: a goal reached (the planner) or aborted (the supervisor), with the final position;
- ``SupervisorState``: the supervisor's full state, many times a second. Applying it reconciles a
  mission whose transitions were missed (the mission service was restarted mid-mission).

Mission states (``TERMINAL`` ones never change again):

| from | to | on |
|---|---|---|
| pending | running | transition ``mission_loaded`` (or a state carrying the mission) |
| pending | rejected | transition ``mission_goal_rejected`` |
| running, returning | braking | a transition to BRAKE for a fault or the safety boundary |
| braking | returning | ``braked_to_rest`` (policy safe_return: SAFE_RETURN to the safe site) |
| braking | awaiting_ack | ``holding`` (policy hold) |
| returning | awaiting_ack | ``safe_site_reached`` |
| awaiting_ack | running | ``acknowledged``: the mission resumes at the goal after the aborted one |
| any live state but pending | awaiting_ack | ``operator_hold``: an operator held the robot (latched) |
| running | completed | ``mission_complete`` |
| any live state | cancelling | a transition to BRAKE with reason ``cancelled`` |
| any live state | cancelled | the final ``cancelled`` transition, or another mission took the robot |
| any live state | failed | the supervisor no longer knows the mission (it restarted) or never answered |

Goal states: pending, active, reached, aborted, and unknown for a goal whose end the service did not see
(it was down). A goal event always wins, even one that arrives after a later goal started. Goal indices
are 0-based here and on the bus; the safe site has index -1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

from shared.messages import (
    DEFAULT_GOAL_TOL_M,
    FailurePolicy,
    GoalEvent,
    GoalSpec,
    GoalStatus,
    MissionGoal,
    Mode,
    PlannerChoice,
    Reason,
    SafeSite,
    SupervisorState,
    Transition,
)

SAFE_SITE_INDEX = -1
# Wall seconds after a later goal became active before an earlier goal without an event is "unknown":
# the planner's reached event and the supervisor's state come from different processes and may cross.
UNKNOWN_GRACE_S = 1.0
# Robot seconds a state may lie before a mission's start and still be a late message of the same robot
# session; further back, robot time started over (a restarted robot) and the state is a new session's.
ROBOT_TIME_BACK_S = 2.0


class MissionState(StrEnum):
    PENDING = "pending"
    RUNNING = "running"
    BRAKING = "braking"
    RETURNING = "returning"
    AWAITING_ACK = "awaiting_ack"
    CANCELLING = "cancelling"
    COMPLETED = "completed"
    CANCELLED = "cancelled"
    REJECTED = "rejected"
    FAILED = "failed"


@dataclass(frozen=True)
class ReasonRule:
    """What a supervisor transition with one reason code does to its mission (issue 12: one table).

    ``state``: the mission state it enters (None: only the mission's last reason changes); ``on_brake``:
    the state instead when the transition goes to BRAKE; ``only_from``: it applies only from these states;
    ``not_from``: never from these.
    """

    state: MissionState | None = None
    on_brake: MissionState | None = None
    only_from: frozenset[MissionState] | None = None
    not_from: frozenset[MissionState] = frozenset()


_NOTE = ReasonRule()
# A fault or the safety boundary: the robot brakes (a cancel in progress stays a cancel).
_FAULT = ReasonRule(on_brake=MissionState.BRAKING, not_from=frozenset({MissionState.CANCELLING}))
_WAIT = ReasonRule(state=MissionState.AWAITING_ACK)
REASON_RULES: dict[Reason, ReasonRule] = {
    Reason.IDLE: _NOTE,
    Reason.RESTORED: _NOTE,
    Reason.MISSION_LOADED: ReasonRule(
        state=MissionState.RUNNING, only_from=frozenset({MissionState.PENDING})
    ),
    Reason.MISSION_GOAL_REJECTED: ReasonRule(
        state=MissionState.REJECTED, only_from=frozenset({MissionState.PENDING})
    ),
    # The mission goes on as it was; the reason says why the request did nothing.
    Reason.ACKNOWLEDGE_REJECTED: _NOTE,
    Reason.CANCEL_REJECTED: _NOTE,
    Reason.RHO_WARN: _NOTE,  # Warning does not change the mission's state, only its last reason
    Reason.RHO_OK: _NOTE,
    Reason.LOCALIZATION_CORRECTED: _NOTE,
    Reason.SAFE_RETURN_RETRY: _NOTE,
    Reason.POSE_JUMP: _FAULT,
    Reason.HEADING_JUMP: _FAULT,
    Reason.POSE_FROZEN: _FAULT,
    Reason.POSE_LOST: _FAULT,
    Reason.TRACKING_LOST: _FAULT,
    Reason.LOCALIZATION_RESET: _FAULT,
    Reason.CORRECTION_TOO_LARGE: _FAULT,
    Reason.ROBOT_RESTART: _FAULT,
    Reason.SUPERVISOR_RESTART: _FAULT,
    Reason.INTERNAL_ERROR: _FAULT,
    Reason.PROCESS_LOST: _FAULT,
    Reason.REFERENCE_STALE: _FAULT,
    Reason.SAFETY_BOUNDARY: _FAULT,
    Reason.GOAL_TIMEOUT: _FAULT,
    Reason.BRAKED_TO_REST: ReasonRule(state=MissionState.RETURNING),
    Reason.HOLDING: _WAIT,
    Reason.SAFE_RETURN_FAILED: _WAIT,
    Reason.SAFE_SITE_REACHED: _WAIT,
    Reason.ACKNOWLEDGED: ReasonRule(state=MissionState.RUNNING),
    Reason.CANCELLED: ReasonRule(state=MissionState.CANCELLED, on_brake=MissionState.CANCELLING),
    Reason.MISSION_COMPLETE: ReasonRule(state=MissionState.COMPLETED),
    # A latched brake that holds under its own reason, as safe_return_failed does: it waits for an
    # acknowledge from the moment it starts braking (the supervisor refuses one until the robot is at rest).
    Reason.OPERATOR_HOLD: ReasonRule(
        state=MissionState.AWAITING_ACK, not_from=frozenset({MissionState.PENDING})
    ),
}
# Reasons after which the robot waits for an operator's acknowledge.
AWAITING_REASONS = frozenset(r for r, rule in REASON_RULES.items() if rule.state == MissionState.AWAITING_ACK)


TERMINAL = frozenset(
    {MissionState.COMPLETED, MissionState.CANCELLED, MissionState.REJECTED, MissionState.FAILED}
)


class GoalState(StrEnum):
    PENDING = "pending"
    ACTIVE = "active"
    REACHED = "reached"
    ABORTED = "aborted"
    UNKNOWN = "unknown"


_ENDED = frozenset({GoalState.REACHED, GoalState.ABORTED})


@dataclass
class GoalRecord:
    """One goal of a mission (index -1: the safe site), with its outcome."""

    index: int
    x: float
    y: float
    on_failure: FailurePolicy | None = None
    goal_tol_m: float | None = None  # None: the mission's
    heading_rad: float | None = None  # the safe site's parking heading (None: no turn; goals have none)
    state: GoalState = GoalState.PENDING
    final: tuple[float, float] | None = None
    error_m: float | None = None
    started_s: float | None = None
    ended_s: float | None = None

    def end(
        self, state: GoalState, final: tuple[float, float] | None, error_m: float | None, stamp_s: float
    ) -> None:
        self.state = state
        self.final = final
        self.error_m = error_m
        self.ended_s = stamp_s


@dataclass
class MissionRecord:
    """A mission as the service knows it; persisted whole after every change."""

    id: str
    robot_id: str
    goals: list[GoalRecord]
    safe_site: GoalRecord
    goal_tol_m: float = DEFAULT_GOAL_TOL_M
    on_failure: FailurePolicy = FailurePolicy.SAFE_RETURN
    name: str = ""
    state: MissionState = MissionState.PENDING
    reason: str = ""
    detail: str = ""
    created_at: str = ""
    created_s: float | None = None
    started_s: float | None = None
    ended_s: float | None = None
    publish_count: int = 1
    planner: PlannerChoice | None = None  # None: the planner service's default
    # Not persisted: wall-clock bookkeeping of this process only.
    active_index: int = -1
    active_since_wall: float = 0.0
    published_wall: float = 0.0
    ended_wall: float | None = None
    settled: bool = False
    fault_ids: list[str] = field(default_factory=list)

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL

    def rmse_m(self) -> float | None:
        """sqrt(mean(d_i^2)) over the reached goals' final errors, safe site included when reached."""
        errors = [g.error_m for g in [*self.goals, self.safe_site] if g.state == GoalState.REACHED]
        values = [e for e in errors if e is not None]
        if not values:
            return None
        return math.sqrt(sum(e * e for e in values) / len(values))

    def to_mission_goal(self, stamp_s: float) -> MissionGoal:
        """The bus message that hands this mission to the supervisor."""
        return MissionGoal(
            stamp_s=stamp_s,
            mission_id=self.id,
            goals=[
                GoalSpec(x=g.x, y=g.y, on_failure=g.on_failure, goal_tol_m=g.goal_tol_m) for g in self.goals
            ],
            safe_site=SafeSite(
                x=self.safe_site.x, y=self.safe_site.y, heading_rad=self.safe_site.heading_rad
            ),
            goal_tol_m=self.goal_tol_m,
            on_failure=self.on_failure,
            planner=self.planner,
        )

    def goal(self, index: int) -> GoalRecord | None:
        if index == SAFE_SITE_INDEX:
            return self.safe_site
        return self.goals[index] if 0 <= index < len(self.goals) else None

    def _enter(
        self, state: MissionState, reason: str, detail: str = "", stamp_s: float | None = None
    ) -> None:
        self.state = state
        self.reason = reason
        self.detail = detail[:256]
        if state in TERMINAL and self.ended_s is None:
            self.ended_s = stamp_s


def state_for(s: SupervisorState) -> MissionState:
    """The mission state that a supervisor state carrying the mission implies."""
    if s.mode == Mode.SAFE_RETURN:
        return MissionState.AWAITING_ACK if s.reason in AWAITING_REASONS else MissionState.RETURNING
    if s.mode == Mode.BRAKE:
        if s.reason in AWAITING_REASONS:
            return MissionState.AWAITING_ACK
        if s.reason == Reason.CANCELLED and not s.latched:
            return MissionState.CANCELLING
        return MissionState.BRAKING
    active = s.active_goal is not None and s.active_goal.active
    if not active and s.reason == Reason.MISSION_COMPLETE:
        return MissionState.COMPLETED
    return MissionState.RUNNING


def apply_transition(m: MissionRecord, t: Transition, current: bool) -> bool:
    """Apply a transition; ``current``: ``m`` is the robot's live mission (for id-less cancel transitions).

    Returns whether ``m`` changed.
    """
    ours = t.mission_id == m.id or (t.mission_id == "" and current)
    if not ours or m.terminal:
        return False
    before = (m.state, m.reason, m.detail)
    rule = REASON_RULES[t.reason]
    target = rule.on_brake if t.to_mode == Mode.BRAKE and rule.on_brake is not None else rule.state
    if rule.only_from is not None and m.state not in rule.only_from or m.state in rule.not_from:
        return False
    if target is None:
        if rule.on_brake is None:  # a note: the state stays, the reason says what happened
            m.reason, m.detail = t.reason, t.detail[:256]
    else:
        if t.reason == Reason.MISSION_LOADED:
            m.started_s = t.stamp_s
        m._enter(target, t.reason, t.detail, t.stamp_s)
    return (m.state, m.reason, m.detail) != before


def apply_goal_event(m: MissionRecord, e: GoalEvent) -> bool:
    """Record a reached or aborted goal (also on a finished mission: the event may come late)."""
    if e.mission_id != m.id:
        return False
    index = SAFE_SITE_INDEX if e.is_safe_site else e.goal_index
    goal = m.goal(index)
    if goal is None:
        return False
    state = GoalState.REACHED if e.status == GoalStatus.REACHED else GoalState.ABORTED
    final = (e.final.x, e.final.y)
    if goal.state == state and goal.final == final and goal.ended_s == e.stamp_s:
        return False
    goal.end(state, final, e.error_m, e.stamp_s)
    return True


def apply_state(
    m: MissionRecord,
    s: SupervisorState,
    now_wall: float,
    pose: tuple[float, float] | None = None,
) -> bool:
    """Follow a supervisor state; ``pose`` (the latest position) stands in for a missed safe-site event.

    Returns whether ``m`` changed.
    """
    if m.terminal:
        return False
    before = _fingerprint(m)
    if s.mission_id == m.id:
        target = state_for(s)
        if m.state == MissionState.PENDING:
            m.started_s = s.stamp_s
        if target != m.state and not (m.state == MissionState.CANCELLING and target == MissionState.BRAKING):
            m._enter(target, s.reason, "", s.stamp_s)
        _follow_goals(m, s, now_wall, pose)
    elif m.state != MissionState.PENDING and _after_the_start(m, s):
        if s.mission_id == "" and s.reason == Reason.CANCELLED:
            m._enter(MissionState.CANCELLED, "cancelled", "", s.stamp_s)
        elif s.mission_id == "":
            m._enter(
                MissionState.FAILED, "supervisor_lost_mission", "the supervisor no longer runs it", s.stamp_s
            )
        else:
            m._enter(
                MissionState.CANCELLED, "superseded", f"mission {s.mission_id} took the robot", s.stamp_s
            )
    return _fingerprint(m) != before


def _after_the_start(m: MissionRecord, s: SupervisorState) -> bool:
    """Whether ``s``, a state without ``m``, was published after the supervisor took ``m`` (or in a new robot
    session): only then does it mean the supervisor no longer runs it.

    The ``mission_loaded`` transition and the states come on two topics, and two topics may cross on the
    way (a route that changes while the peers connect): the state published just before the load can land
    after the transition. Its stamp is not later than the load's, so it says nothing about ``m``.
    """
    if m.started_s is None:
        return True
    return s.stamp_s > m.started_s or s.stamp_s < m.started_s - ROBOT_TIME_BACK_S


def _follow_goals(
    m: MissionRecord, s: SupervisorState, now_wall: float, pose: tuple[float, float] | None
) -> None:
    ag = s.active_goal
    if ag is not None and ag.active and not ag.is_safe_site and s.mode in (Mode.RUN, Mode.WARNING):
        goal = m.goal(ag.goal_index)
        if goal is not None and goal.state == GoalState.PENDING:
            goal.state = GoalState.ACTIVE
            goal.started_s = s.stamp_s
        if ag.goal_index != m.active_index:
            m.active_index = ag.goal_index
            m.active_since_wall = now_wall
    if ag is not None and ag.active and ag.is_safe_site and s.mode == Mode.SAFE_RETURN:
        site = m.safe_site
        if site.state != GoalState.ACTIVE:
            site.state, site.final, site.error_m = GoalState.ACTIVE, None, None
            site.started_s, site.ended_s = s.stamp_s, None
    if (
        s.mode == Mode.SAFE_RETURN
        and s.reason == Reason.SAFE_SITE_REACHED
        and m.safe_site.state == GoalState.ACTIVE
    ):
        # The planner's safe-site event normally records this; without it, the latest pose is the best
        # final position there is (the event, if it comes, overwrites it).
        site = m.safe_site
        final = pose
        error = math.hypot(pose[0] - site.x, pose[1] - site.y) if pose is not None else None
        site.end(GoalState.REACHED, final, error, s.stamp_s)
    if m.active_index > 0 and now_wall - m.active_since_wall >= UNKNOWN_GRACE_S:
        for goal in m.goals[: m.active_index]:
            if goal.state in (GoalState.PENDING, GoalState.ACTIVE):
                goal.state = GoalState.UNKNOWN


def settle(m: MissionRecord, now_wall: float, pose: tuple[float, float] | None = None) -> bool:
    """Give the goals of an ended mission that saw no end event their final state, after a grace.

    A completed mission passed all its goals, so a goal without an event is unknown; the goal (or safe-site
    leg) that a cancel interrupted is aborted where the robot came to rest. Returns whether ``m`` changed.
    """
    if not m.terminal or m.settled or m.ended_wall is None or now_wall - m.ended_wall < UNKNOWN_GRACE_S:
        return False
    m.settled = True
    before = _fingerprint(m)
    for goal in [*m.goals, m.safe_site]:
        if goal.state == GoalState.ACTIVE and m.state != MissionState.COMPLETED:
            error = math.hypot(pose[0] - goal.x, pose[1] - goal.y) if pose is not None else None
            goal.end(GoalState.ABORTED, pose, error, m.ended_s if m.ended_s is not None else 0.0)
        elif m.state == MissionState.COMPLETED and goal.index >= 0 and goal.state not in _ENDED:
            goal.state = GoalState.UNKNOWN
    return _fingerprint(m) != before


def _fingerprint(m: MissionRecord) -> tuple[object, ...]:
    goals = tuple((g.state, g.final, g.error_m, g.started_s, g.ended_s) for g in [*m.goals, m.safe_site])
    return (m.state, m.reason, m.detail, m.started_s, m.ended_s, goals)
