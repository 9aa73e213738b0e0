"""HTTP schemas of the mission service, one family per resource (``...Create`` in, ``...Public`` out).

Input schemas reuse the bus contract's models where they fit (a goal is a :class:`shared.messages.GoalSpec`)
and forbid unknown fields, so a typo is a 422 that names the field instead of a silently ignored value.
Goal indices are 0-based everywhere in the API, as on the bus: the paper's "goal 5" is ``index`` 4.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.mission.core import GoalState, MissionState
from shared.messages import (
    DEFAULT_GOAL_TOL_M,
    WHEEL_FAULTS,
    FailurePolicy,
    FaultKind,
    GoalSpec,
    HoldCode,
    Mode,
    PlannerChoice,
    SafeSite,
)

# Kinds whose ``magnitude`` means something (m, rad or s; see shared.messages.FaultKind).
MAGNITUDE_KINDS = frozenset(
    {
        FaultKind.POSE_JUMP,
        FaultKind.HEADING_JUMP,
        FaultKind.POSE_NOISE,
        FaultKind.POSE_DELAY,
        FaultKind.POSE_CORRECTION,
        FaultKind.CAMERA_OCCLUSION,  # the covered fraction of the image
    }
)
MAX_FAULTS_PER_MISSION = 16


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Message(_Out):
    """A plain acknowledgement."""

    message: str


# --- faults ---------------------------------------------------------------------------------------


class TriggerNow(_In):
    """Take effect as soon as the target service receives the fault."""

    type: Literal["now"] = "now"


class TriggerAtGoal(_In):
    """Take effect when the robot arrives at (has reached) goal ``at_goal_index`` of the mission."""

    type: Literal["at_goal"]
    at_goal_index: int = Field(
        ge=0, le=999, description="0-based goal index: the paper's 'goal 5' is 4. Fires on arrival there."
    )


class TriggerAfter(_In):
    """Take effect ``after_s`` seconds of robot time after the request."""

    type: Literal["after"]
    after_s: float = Field(gt=0.0, le=1.0e5, description="robot seconds from now")


class TriggerAtTime(_In):
    """Take effect at an absolute robot time."""

    type: Literal["at_time"]
    at_s: float = Field(ge=0.0, le=1.0e7, description="robot time, s")


FaultTrigger = Annotated[
    TriggerNow | TriggerAtGoal | TriggerAfter | TriggerAtTime, Field(discriminator="type")
]


class FaultCreate(_In):
    """A fault of the localization (pose_*) or robot (wheel_*) vocabulary, or ``clear``."""

    kind: FaultKind
    wheel: int | None = Field(default=None, ge=0, le=3, description="wheel faults: 0 FL, 1 FR, 2 RL, 3 RR")
    magnitude: float | None = Field(
        default=None,
        ge=0.0,
        le=100.0,
        description="pose_jump m, heading_jump rad, pose_noise m (std), pose_delay s, pose_correction m; "
        "null: the default",
    )
    duration_s: float | None = Field(
        default=None, gt=0.0, le=1.0e5, description="robot s; null: until cleared"
    )
    trigger: FaultTrigger = Field(default_factory=TriggerNow)
    mission_id: str | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        description="the mission it belongs to (default: the live one)",
    )

    @model_validator(mode="after")
    def _check_kind(self) -> FaultCreate:
        if self.kind in WHEEL_FAULTS and self.wheel is None:
            raise ValueError(f"{self.kind.value} needs a wheel index 0-3")
        if self.kind not in WHEEL_FAULTS and self.wheel is not None:
            raise ValueError(f"{self.kind.value} takes no wheel index")
        if self.magnitude is not None and self.kind not in MAGNITUDE_KINDS:
            raise ValueError(f"{self.kind.value} takes no magnitude")
        if self.kind == FaultKind.CLEAR and self.duration_s is not None:
            raise ValueError("clear takes no duration_s")
        return self


class MissionFaultCreate(FaultCreate):
    """A fault armed together with a new mission (it belongs to that mission)."""

    @model_validator(mode="after")
    def _no_mission(self) -> MissionFaultCreate:
        if self.mission_id is not None:
            raise ValueError("a fault inside a mission request belongs to that mission: leave out mission_id")
        return self


FaultAction = Literal["armed", "applied", "cleared"]
FaultState = Literal["sent", "armed", "applied", "cleared"]


class FaultEventPublic(_Out):
    service: str
    action: FaultAction
    stamp_s: float = Field(description="robot time, s")
    received_at: str


class TransitionPublic(_Out):
    id: int
    robot_id: str
    stamp_s: float = Field(description="robot time, s")
    from_mode: Mode
    to_mode: Mode
    reason: str
    detail: str
    mission_id: str
    goal_index: int = Field(description="0-based; -1: the safe site or none")
    received_at: str


class TransitionsPublic(_Out):
    data: list[TransitionPublic]
    count: int = Field(description="transitions matching the filter in all")


class FaultPublic(_Out):
    id: str
    robot_id: str
    mission_id: str | None
    kind: FaultKind
    wheel: int | None
    magnitude: float | None
    duration_s: float | None
    trigger: dict[str, object] = Field(description="the trigger as requested")
    bus_trigger: dict[str, object] = Field(description="the trigger as sent on the bus (robot time)")
    created_at: str
    created_s: float | None = Field(description="robot time when injected")
    state: FaultState = Field(description="the furthest any target service got with it")
    applied_s: float | None
    cleared_s: float | None
    events: list[FaultEventPublic]
    supervisor_reaction: list[TransitionPublic] = Field(
        description="supervisor transitions from the moment the fault took effect (up to 10)"
    )
    detected: bool = Field(description="the supervisor went to BRAKE after the fault took effect")
    detection_latency_s: float | None = Field(description="robot s from the fault to BRAKE")


class FaultsPublic(_Out):
    data: list[FaultPublic]
    count: int


# --- missions -------------------------------------------------------------------------------------


class GoalCreate(GoalSpec):
    """One goal: a point in the world frame (m) and, optionally, its own failure policy and tolerance."""


class MissionCreate(_In):
    """A goal sequence for the robot; the supervisor executes it goal after goal."""

    goals: list[GoalCreate] = Field(min_length=1, max_length=1000)
    safe_site: SafeSite = Field(
        default_factory=lambda: SafeSite(x=0.0, y=0.0),
        description="where the robot returns after a brake; with heading_rad (rad) it then turns in place "
        "there to face it (issue 11); without (null): the paper's safe site, no turn",
    )
    goal_tol_m: float = Field(
        default=DEFAULT_GOAL_TOL_M, gt=0.0, le=5.0, description="a goal is reached within this, m"
    )
    on_failure: FailurePolicy = Field(
        default=FailurePolicy.SAFE_RETURN, description="after a brake: return to the safe site, or hold"
    )
    name: str = Field(default="", max_length=64)
    faults: list[MissionFaultCreate] = Field(default_factory=list, max_length=MAX_FAULTS_PER_MISSION)
    planner: PlannerChoice | None = Field(
        default=None,
        description='paper, governed or baseline (README "Planners"); default: the planner service\'s own',
    )


class PointPublic(_Out):
    x: float
    y: float


class GoalPublic(_Out):
    index: int = Field(description="0-based; -1 is the safe site")
    x: float
    y: float
    on_failure: FailurePolicy | None
    goal_tol_m: float | None = Field(description="its own tolerance, m; null: the mission's")
    heading_rad: float | None = Field(
        default=None, description="the safe site's parking heading, rad; null: none (goals have none)"
    )
    state: GoalState
    final: PointPublic | None = Field(description="where the robot came to rest")
    error_m: float | None = Field(description="distance of the final position from the goal, m")
    started_s: float | None = Field(description="robot time the goal became active")
    ended_s: float | None = Field(description="robot time it was reached or aborted")


class MissionPublic(_Out):
    id: str
    robot_id: str
    name: str
    state: MissionState
    reason: str = Field(description="the last supervisor reason that concerned the mission")
    detail: str
    goal_tol_m: float
    on_failure: FailurePolicy
    planner: PlannerChoice | None = Field(description="the planner the mission named (null: the default)")
    created_at: str
    created_s: float | None = Field(description="robot time at creation")
    started_s: float | None
    ended_s: float | None
    goals: list[GoalPublic]
    safe_site: GoalPublic
    goals_reached: int
    rmse_m: float | None = Field(description="sqrt(mean(d^2)) over reached goals, safe site included")
    fault_ids: list[str]


class MissionsPublic(_Out):
    data: list[MissionPublic]
    count: int


class SamplePublic(_Out):
    """One sample of a mission's history (10 per robot second); null: not known at that sample."""

    t: float = Field(description="robot time, s")
    x: float | None = Field(description="pose, m")
    y: float | None = Field(description="pose, m")
    theta: float | None = Field(description="pose, rad")
    v_ref: float | None = Field(description="the planner's reference, m/s")
    omega_ref: float | None = Field(description="the planner's reference, rad/s")
    v_cmd: float | None = Field(description="the supervisor's gated command, m/s")
    omega_cmd: float | None = Field(description="the supervisor's gated command, rad/s")
    v_meas: float | None = Field(description="the actuator's measured body speed, m/s")
    omega_meas: float | None = Field(description="the actuator's measured yaw rate, rad/s")
    wheel_speed_mps: list[float] | None = Field(
        description="measured rim speed per wheel (FL, FR, RL, RR), m/s"
    )
    u: list[float] | None = Field(description="normalized drive command per wheel")
    mode: Mode | None = Field(description="the supervisor's mode")
    rho: float | None = Field(description="E / O")
    E: float | None = Field(description="distance from the safety-circle centre, m")
    O: float | None = Field(description="safety-circle radius, m")
    circle_x: float | None = Field(description="safety-circle centre of the segment, m (null: no segment)")
    circle_y: float | None = Field(description="safety-circle centre of the segment, m (null: no segment)")


class HistoryPublic(_Out):
    """What a mission did: its samples, transitions and goals, for plots and replays."""

    mission_id: str
    samples: list[SamplePublic] = Field(description="oldest first, at most max_samples, spread evenly")
    samples_stored: int = Field(description="samples stored for the mission (before downsampling)")
    period_s: float = Field(description="robot s between two stored samples")
    transitions: list[TransitionPublic] = Field(description="oldest first, as GET /missions/{id}/transitions")
    goals: list[GoalPublic] = Field(description="as in GET /missions/{id}")
    safe_site: GoalPublic


# --- supervisor -----------------------------------------------------------------------------------


class ActiveGoalPublic(_Out):
    active: bool
    mission_id: str
    goal_index: int
    x: float
    y: float
    goal_tol_m: float
    is_safe_site: bool
    attempt: int = Field(description="approach of this goal (the safe return's re-approaches count up)")
    planner: PlannerChoice | None = Field(description="the planner the mission named (null: the default)")


class CirclePublic(_Out):
    x: float
    y: float
    r: float = Field(description="radius O, m")


class SupervisorPublic(_Out):
    mode: Mode
    reason: str
    rho: float = Field(description="E / O")
    rho_warn: float | None = Field(description="the supervisor's WARNING threshold on rho (null: not told)")
    E: float = Field(description="distance from the safety-circle centre, m")
    O: float = Field(description="safety-circle radius, m")
    latched: bool
    mission_id: str
    goal_index: int
    goals_done: int
    active_goal: ActiveGoalPublic | None
    safety_circle: CirclePublic | None = Field(description="the supervisor's circle of the current segment")
    stamp_s: float = Field(description="robot time of the state")
    age_s: float = Field(description="wall s since it was received")


class AcknowledgeRequest(_In):
    mission_id: str | None = Field(
        default=None, min_length=1, max_length=64, description="default: the live one"
    )


class HoldRequest(_In):
    """An operator's hold: the robot brakes and latches in any mode until an acknowledge."""

    code: HoldCode = Field(default="operator", description="why the robot is held")
    detail: str = Field(default="", max_length=256, description="the operator's words, for the log")


class ControlResult(_Out):
    mission_id: str = Field(description="the mission addressed; empty: the supervisor had none (a hold)")
    op: Literal["acknowledge", "cancel"]
    outcome: Literal["accepted", "pending"] = Field(
        description="pending: the supervisor has not answered yet"
    )
    mission: MissionPublic | None = Field(
        description="null only for the acknowledge of a hold of a robot without a mission of this service"
    )


# --- robots and health ----------------------------------------------------------------------------


class ServicePublic(_Out):
    name: str
    alive: bool
    last_message_age_s: float | None = Field(description="wall s since its stream was last seen (own robot)")


class RobotPublic(_Out):
    robot_id: str
    services: list[ServicePublic]
    healthy: bool = Field(description="every service of the stack holds its liveliness token")
    missing: list[str]
    served: bool = Field(
        default=False,
        description="this service runs its missions (GOALREACH_FLEET): /api/v1/robots/{robot_id}/... answer",
    )
    default: bool = Field(default=False, description="the robot that /api/v1/missions etc. address")


class RobotsPublic(_Out):
    data: list[RobotPublic]
    count: int


class HealthPublic(_Out):
    status: Literal["ok"]
    robot_id: str
    fleet: list[str] = Field(default_factory=list, description="the robots served, the default one first")
    clock: str
    speed: float
    mission_area_m: float = Field(description="goals and the safe site lie within |x|, |y| <= this, m")
    counters: dict[str, int] = Field(
        default_factory=dict,
        description="what the limits refused or dropped since the start (HTTP, WebSocket, bus inbox)",
    )


class ReadyPublic(_Out):
    ready: bool
    checks: dict[str, bool]


# --- telemetry ------------------------------------------------------------------------------------


class PosePublic(_Out):
    x: float
    y: float
    theta: float
    valid: bool
    stamp_s: float


class SpeedPublic(_Out):
    v: float = Field(description="m/s")
    omega: float = Field(description="rad/s")
    stamp_s: float


class TransitionBrief(_Out):
    id: int
    stamp_s: float
    from_mode: Mode
    to_mode: Mode
    reason: str
    mission_id: str


class TelemetryFrame(_Out):
    """One frame of the live stream (also sent on the WebSocket, ``type`` = ``telemetry``)."""

    type: Literal["telemetry"] = "telemetry"
    seq: int
    wall_s: float
    robot_s: float | None
    robot_id: str
    pose: PosePublic | None
    reference: SpeedPublic | None = Field(description="the planner's (v, omega)")
    command: SpeedPublic | None = Field(description="the supervisor's gated (v, omega)")
    measured: SpeedPublic | None = Field(description="the actuator's measured body (v, omega)")
    wheel_speed_mps: list[float] | None
    u: list[float] | None
    supervisor: SupervisorPublic | None
    mission_id: str | None
    mission_state: MissionState | None
    events_version: int = Field(description="changes whenever a mission, fault or transition is stored")
    recent_transitions: list[TransitionBrief] = Field(
        description="the latest transitions, oldest first: a mode held for one frame is not missed"
    )


class TicketPublic(_Out):
    ticket: str = Field(description="pass as ?ticket= to WS /api/v1/telemetry/ws; good for one connection")
    expires_in_s: float = Field(description="wall s it stays valid")


class TrailPublic(_Out):
    points: list[list[float]] = Field(description="[robot_s, x, y] of the estimated trajectory")
