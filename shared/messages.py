"""Message models of every bus topic (BRIEF section 3), shared by the services and the HTTP API.

Encoding is the JSON of the model. Every message carries ``stamp_s`` (robot time, s) and ``seq`` (a
per-publisher counter). Physical fields carry their unit in their name. Models forbid unknown fields and
non-finite numbers, so a malformed or out-of-contract message fails :func:`decode` and is dropped by the
receiving node instead of reaching its core.

Wheel order everywhere: 0 front-left, 1 front-right, 2 rear-left, 3 rear-right.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from shared.keys import Topic

N_WHEELS = 4
LEFT_WHEELS = (0, 2)
RIGHT_WHEELS = (1, 3)

FourFloats = Annotated[list[float], Field(min_length=N_WHEELS, max_length=N_WHEELS)]
WheelIndex = Annotated[int, Field(ge=0, lt=N_WHEELS)]
Stamp = Annotated[float, Field(ge=0.0, description="robot time, s")]
Seq = Annotated[int, Field(ge=0, description="per-publisher message counter")]

# Bounded coordinates end to end (issue 15): every planar position on the bus lies within +-WORLD_LIMIT_M, so
# no core ever meets a coordinate it cannot turn into a message again (an unbounded pose once made the
# supervisor's brake raise on building a Point). The mission service's geofence is tighter still.
WORLD_LIMIT_M = 1.0e4
# Speeds no 6000 kg field robot reaches (its drives top out near 9 m/s at full stroke): anything beyond is
# an impossible input, refused at the edge.
SPEED_LIMIT_MPS = 20.0
YAW_RATE_LIMIT_RADPS = 20.0
Coord = Annotated[float, Field(ge=-WORLD_LIMIT_M, le=WORLD_LIMIT_M, description="m")]
Angle = Annotated[float, Field(ge=-1.0e3, le=1.0e3, description="rad")]
Speed = Annotated[float, Field(ge=-SPEED_LIMIT_MPS, le=SPEED_LIMIT_MPS, description="m/s")]
YawRate = Annotated[float, Field(ge=-YAW_RATE_LIMIT_RADPS, le=YAW_RATE_LIMIT_RADPS, description="rad/s")]
Epoch = Annotated[
    int,
    Field(
        default=0,
        ge=0,
        lt=2**63,
        description="robot session id, new at every robot start (0: the robot does not say); a consumer "
        "that sees robot time go backwards resets only when the epoch changed",
    ),
]


# The goal tolerance of a mission when it names none: the paper's goalTol (table 3), one constant for every
# message, model and core that needs a default (the planner's profile keeps its own, trained value).
DEFAULT_GOAL_TOL_M = 0.10


class PlannerChoice(StrEnum):
    """Which goal-reaching planner runs (README "Planners"): names a user can pick, never a profile file."""

    PAPER = "paper"  # the paper's Q-learning planner: its table, hysteresis and zero-lock (table 3 profile)
    GOVERNED = "governed"  # ours: the Q-table retrained with the stopping and turn governors
    BASELINE = "baseline"  # classical move-to-pose under the same limits (services/planner/baseline.py)


class Reason(StrEnum):
    """Reason codes of the supervisor's transitions and state: the one vocabulary of the bus contract.

    The supervisor emits them (services/supervisor/core.py's transition table), the mission service maps
    each to a mission state (services/mission/core.py ``REASON_RULES``) and the dashboard explains each
    (web/app.js ``REASON_TEXT``); a test checks that all three cover every code.
    """

    IDLE = "idle"
    MISSION_LOADED = "mission_loaded"
    MISSION_GOAL_REJECTED = "mission_goal_rejected"
    ACKNOWLEDGE_REJECTED = "acknowledge_rejected"
    CANCEL_REJECTED = "cancel_rejected"
    RESTORED = "restored"
    # localization faults (brake)
    POSE_JUMP = "pose_jump"
    HEADING_JUMP = "heading_jump"
    POSE_FROZEN = "pose_frozen"
    POSE_LOST = "pose_lost"
    TRACKING_LOST = "tracking_lost"
    LOCALIZATION_RESET = "localization_reset"
    CORRECTION_TOO_LARGE = "correction_too_large"
    # an announced localization correction within its bound: no brake, the segment is re-planned
    LOCALIZATION_CORRECTED = "localization_corrected"
    # restarts and internal faults (brake and hold)
    ROBOT_RESTART = "robot_restart"
    SUPERVISOR_RESTART = "supervisor_restart"
    INTERNAL_ERROR = "internal_error"
    # streams and processes (brake)
    PROCESS_LOST = "process_lost"
    REFERENCE_STALE = "reference_stale"
    # the paper's safety circle
    SAFETY_BOUNDARY = "safety_boundary"
    RHO_WARN = "rho_warn"
    RHO_OK = "rho_ok"
    # progress
    GOAL_TIMEOUT = "goal_timeout"
    BRAKED_TO_REST = "braked_to_rest"
    HOLDING = "holding"
    SAFE_RETURN_RETRY = "safe_return_retry"
    SAFE_RETURN_FAILED = "safe_return_failed"
    SAFE_SITE_REACHED = "safe_site_reached"
    ACKNOWLEDGED = "acknowledged"
    CANCELLED = "cancelled"
    MISSION_COMPLETE = "mission_complete"
    # an operator's hold (issue 16): brake and latch in any mode, no safe return, until an acknowledge
    OPERATOR_HOLD = "operator_hold"


class MessageError(ValueError):
    """A payload that does not match its topic's message model."""


class Message(BaseModel):
    """Base of every bus message."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    stamp_s: Stamp
    seq: Seq = 0


# --- robot <-> actuator ---------------------------------------------------------------------------


class WheelState(Message):
    """Measured wheel state, published by the robot at 100 Hz of robot time."""

    wheel_speed_mps: FourFloats = Field(description="measured rim speed r * omega_wheel per wheel, m/s")
    drive_pressure_pa: FourFloats | None = Field(
        default=None, description="motor load pressure per wheel, Pa (when the robot has the sensors)"
    )
    watchdog_tripped: bool = Field(default=False, description="drives neutral and brakes on: no command")
    lockstep: bool = Field(default=False, description="the robot waits for the answering wheel_cmd")
    epoch: Epoch = 0


class ActuatorTelemetry(BaseModel):
    """Per-wheel internals of the actuator law, carried with each wheel command."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    v_d_mps: FourFloats = Field(description="desired rim speed per wheel, m/s")
    e_mps: FourFloats = Field(description="tracking error v - v_d per wheel, m/s")
    u_ff: FourFloats = Field(description="feedforward part of the drive command")
    u_fb: FourFloats = Field(description="feedback part of the drive command")
    chi_hat: FourFloats = Field(description="adaptive variable of the RAC law")
    barrier_saturated: bool = Field(default=False, description="E >= O: log barrier saturated and flagged")


class WheelCmd(Message):
    """Normalized drive commands u in [-1, 1] per wheel; ``stamp_s`` echoes the wheel state answered."""

    u: FourFloats = Field(description="normalized valve/pump command per wheel, dimensionless")
    telemetry: ActuatorTelemetry | None = None

    @model_validator(mode="after")
    def _check_range(self) -> WheelCmd:
        # Finite by now (allow_inf_nan), so the extremes decide; a generator over abs() cost a microsecond
        # or two on every wheel command, at 100 Hz on both ends.
        if max(self.u) > 1.0 or min(self.u) < -1.0:
            raise ValueError("drive commands must lie in [-1, 1]")
        return self


class Clock(Message):
    """Robot time, once per camera frame (every ``ticks_per_frame`` control ticks).

    The supervisor's clock: it runs on robot time even when no pose or reference comes (stale streams, a
    lost process). A separate 20 Hz topic rather than the 100 Hz wheel state, of which only every fifth is
    needed there: a real robot's driver publishes it next to its wheel states.
    """

    lockstep: bool = False
    epoch: Epoch = 0


# --- robot -> localization ------------------------------------------------------------------------


class Truth(Message):
    """Ground-truth planar state of the simulated robot (absent on a real robot)."""

    x_m: Coord
    y_m: Coord
    theta_rad: Angle
    v_mps: Speed = Field(description="body forward speed, m/s")
    omega_radps: YawRate = Field(description="body yaw rate, rad/s")
    epoch: Epoch = 0


class TrackingState(StrEnum):
    """Visual SLAM tracking states (ORB-SLAM3 vocabulary)."""

    NOT_INITIALIZED = "NOT_INITIALIZED"
    OK = "OK"
    RECENTLY_LOST = "RECENTLY_LOST"
    LOST = "LOST"


class Pose(Message):
    """Planar pose estimate x_msr = [x, y, theta], published once per camera frame (20 Hz).

    The localization publishes a message for every frame it processes: when tracking is lost it sends
    ``valid = false`` with its tracking state, so consumers can tell a lost track from a silent process.
    """

    x_m: Coord
    y_m: Coord
    theta_rad: Angle
    valid: bool = True
    tracking: TrackingState = TrackingState.OK
    resets: int = Field(default=0, ge=0, description="map resets since start")
    source: str = Field(default="standin", max_length=32)
    # Announced corrections (issue 11): a loop closure, relocalization or map merge moves the estimate on
    # purpose. ``corrections`` counts them; the last one moved the pose by ``correction_m`` /
    # ``correction_rad``. The supervisor re-plans on an announced correction within its bound and brakes
    # on an unannounced jump, so a correction must be announced in the very message that carries it.
    map_id: int = Field(default=0, ge=0, description="id of the map the pose is in")
    corrections: int = Field(default=0, ge=0, description="announced corrections since start")
    correction_m: float = Field(default=0.0, ge=0.0, le=WORLD_LIMIT_M, description="last correction, m")
    correction_rad: float = Field(default=0.0, ge=0.0, le=4.0, description="last correction, rad")


# --- planner <-> supervisor <-> actuator ----------------------------------------------------------


class Reference(Message):
    """The planner's (v, omega) reference for the pose with the same stamp, plus diagnostics."""

    v_mps: Speed
    omega_radps: YawRate
    valid: bool = Field(default=True, description="false when the planner had no pose or no goal")
    goal_index: int = Field(default=-1, ge=-1)
    mission_id: str = Field(default="", max_length=64)
    attempt: int = Field(default=0, ge=0, le=1000, description="the goal's approach (ActiveGoal.attempt)")
    goal_reached: bool = Field(default=False, description="goal reached and robot at rest")
    d_m: float = Field(default=0.0, ge=0.0, description="distance to the goal, m")
    e_rad: float = Field(default=0.0, description="heading error, rad")
    state_index: int = Field(default=-1, ge=-1, description="flattened Q-table state")
    action_raw: int = Field(default=-1, ge=-1, description="greedy action of the Q-table")
    action_exec: int = Field(default=-1, ge=-1, description="action after hysteresis / zero-lock")
    hysteresis_active: bool = False
    zero_lock_active: bool = False


class Mode(StrEnum):
    """Supervisor modes (paper's section 3.3)."""

    RUN = "RUN"
    WARNING = "WARNING"
    BRAKE = "BRAKE"
    SAFE_RETURN = "SAFE_RETURN"


class Command(Message):
    """Gated body reference for the actuator, with the safety circle's E and O for the RAC barrier."""

    v_mps: Speed
    omega_radps: YawRate
    E_m: float = Field(
        ge=0.0, le=4 * WORLD_LIMIT_M, description="distance of the pose from the safety-circle centre, m"
    )
    O_m: float = Field(gt=0.0, le=4 * WORLD_LIMIT_M, description="safety-circle radius, m")
    mode: Mode = Mode.RUN


class Point(BaseModel):
    """A planar point in the world frame, m."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    x: float = Field(ge=-WORLD_LIMIT_M, le=WORLD_LIMIT_M, description="m")
    y: float = Field(ge=-WORLD_LIMIT_M, le=WORLD_LIMIT_M, description="m")


# How close to its parking heading a robot must face at the safe site when a message names no tolerance (the
# supervisor sends its SupervisorParams.heading_tol_rad): one constant for every message and core.
DEFAULT_HEADING_TOL_RAD = 0.05


class SafeSite(Point):
    """The mission's safe site, with an optional parking heading.

    ``heading_rad`` None is the paper's safe site: a position only, no turn. With a heading the robot, once
    within d_s, turns in place to face it (within the supervisor's ``heading_tol_rad``) before the site counts
    as reached: a robot that parks facing the way it left sees its first views again, where the SLAM can
    close its loop (issue 11).
    """

    heading_rad: float | None = Field(
        default=None, ge=-2.0 * math.pi, le=2.0 * math.pi, description="parking heading, rad; None: no turn"
    )


class FailurePolicy(StrEnum):
    """What the supervisor does after it braked during a goal (fault, safety boundary, lost process).

    Either way the supervisor latches: the mission resumes at the next goal only after an acknowledge.
    """

    SAFE_RETURN = "safe_return"  # the paper: brake, then return to the safe site and wait there
    HOLD = "hold"  # brake and wait where the robot stopped


class GoalSpec(Point):
    """One goal of a mission, with an optional failure policy and tolerance of its own."""

    on_failure: FailurePolicy | None = Field(default=None, description="None: the mission's policy")
    goal_tol_m: float | None = Field(
        default=None, gt=0.0, le=5.0, description="reached within this, m; None: the mission's tolerance"
    )


class MissionGoal(Message):
    """A goal sequence for the supervisor to execute, replacing any mission in progress."""

    mission_id: str = Field(min_length=1, max_length=64)
    goals: list[GoalSpec] = Field(min_length=1, max_length=1000)
    safe_site: SafeSite = SafeSite(x=0.0, y=0.0)
    goal_tol_m: float = Field(default=DEFAULT_GOAL_TOL_M, gt=0.0, le=5.0)
    on_failure: FailurePolicy = FailurePolicy.SAFE_RETURN
    start_index: int = Field(default=0, ge=0)
    planner: PlannerChoice | None = Field(default=None, description="None: the planner service's own choice")

    @field_validator("safe_site", mode="before")
    @classmethod
    def _plain_point(cls, value: object) -> object:
        # A plain Point (a caller from before the heading) is a safe site without one.
        if isinstance(value, Point) and not isinstance(value, SafeSite):
            return {"x": value.x, "y": value.y}
        return value

    @model_validator(mode="after")
    def _check_start(self) -> MissionGoal:
        if self.start_index >= len(self.goals):
            raise ValueError("start_index must point at one of the goals")
        return self


# Why an operator holds the robot (MissionControl ``hold``); it goes into the transition's detail.
HoldCode = Literal["operator", "obstacle", "person", "maintenance", "other"]


class MissionControl(Message):
    """Operator control: cancel or acknowledge the mission in progress, or hold the robot.

    ``hold`` is the operator's stop (issue 16): the supervisor brakes with the paper's bounded deceleration
    in any mode, with or without a mission, latches, and never starts a safe return; only an ``acknowledge``
    releases it. A hold names no mission (``mission_id`` may be empty); the acknowledge that releases it
    names the supervisor's mission, or none when it has none. A cancel always names its mission.
    """

    mission_id: str = Field(default="", max_length=64, description="the mission; a hold may name none")
    op: Literal["cancel", "acknowledge", "hold"]
    code: HoldCode = Field(default="operator", description="why the robot is held (hold only)")
    detail: str = Field(default="", max_length=256, description="the operator's words (hold only)")

    @model_validator(mode="after")
    def _check_mission(self) -> MissionControl:
        if self.op == "cancel" and not self.mission_id:
            raise ValueError("a cancel must name its mission_id")
        return self


class ActiveGoal(Message):
    """The goal the planner pursues now; ``active = false`` means hold still."""

    active: bool
    mission_id: str = Field(default="", max_length=64)
    goal_index: int = Field(default=-1, ge=-1, description="-1 for the safe site or no goal")
    x_m: Coord = 0.0
    y_m: Coord = 0.0
    goal_tol_m: float = Field(default=DEFAULT_GOAL_TOL_M, gt=0.0)
    is_safe_site: bool = False
    # The safe site's parking heading (None: no turn, the paper's behaviour): once within goal_tol_m the
    # planner turns in place until the heading is within heading_tol_rad, then rests.
    heading_rad: float | None = Field(default=None, ge=-2.0 * math.pi, le=2.0 * math.pi)
    heading_tol_rad: float = Field(default=DEFAULT_HEADING_TOL_RAD, gt=0.0, le=math.pi)
    # A new approach to the same goal (the safe return's re-approach): the planner starts the goal afresh.
    attempt: int = Field(default=0, ge=0, le=1000)
    planner: PlannerChoice | None = Field(default=None, description="None: the planner service's own choice")


class SupervisorState(Message):
    """Supervisor state, published every T_s."""

    mode: Mode
    reason: Reason = Field(description="reason code of the last transition")
    rho: float = Field(ge=0.0, description="E / O")
    E_m: float = Field(ge=0.0)
    O_m: float = Field(gt=0.0)
    latched: bool = False
    mission_id: str = Field(default="", max_length=64)
    goal_index: int = Field(default=-1, ge=-1, description="index of the active goal, -1 if none")
    goals_done: int = Field(default=0, ge=0)
    active_goal: ActiveGoal | None = None
    circle_x_m: float = Field(default=0.0, description="safety-circle centre of the current segment, m")
    circle_y_m: float = 0.0
    rho_warn: float | None = Field(
        default=None, gt=0.0, lt=1.0, description="the supervisor's WARNING threshold on rho (its profile's)"
    )


class Transition(Message):
    """One supervisor mode change."""

    from_mode: Mode
    to_mode: Mode
    reason: Reason
    detail: str = Field(default="", max_length=256)
    mission_id: str = Field(default="", max_length=64)
    goal_index: int = Field(default=-1, ge=-1)


class GoalStatus(StrEnum):
    REACHED = "reached"
    ABORTED = "aborted"


class GoalEvent(Message):
    """A goal reached (and the robot at rest) or aborted; ``final`` is where the robot rests."""

    mission_id: str = Field(default="", max_length=64)
    goal_index: int = Field(ge=-1, description="-1 for the safe site")
    is_safe_site: bool = False
    goal: Point
    final: Point
    error_m: float = Field(ge=0.0)
    status: GoalStatus = GoalStatus.REACHED


# --- faults ---------------------------------------------------------------------------------------


class FaultKind(StrEnum):
    """Fault vocabulary (PX4-style: off, stuck, garbage, wrong, delayed), plus wheel faults."""

    POSE_JUMP = "pose_jump"  # wrong: the pose jumps by ``magnitude`` m
    HEADING_JUMP = "heading_jump"  # wrong: the heading jumps by ``magnitude`` rad
    POSE_DROPOUT = "pose_dropout"  # off: tracking lost, no valid pose
    POSE_FREEZE = "pose_freeze"  # stuck: the same pose repeats
    POSE_NOISE = "pose_noise"  # garbage: white noise of std ``magnitude`` m on the position
    POSE_DELAY = "pose_delay"  # delayed: poses arrive ``magnitude`` s late
    # announced: the pose moves ``magnitude`` m for good, and says so (a loop closure's correction)
    POSE_CORRECTION = "pose_correction"
    WHEEL_STUCK = "wheel_stuck"  # wheel ``wheel`` seizes
    WHEEL_POWER_LOSS = "wheel_power_loss"  # wheel ``wheel``'s drive delivers no flow
    CAMERA_BLACKOUT = "camera_blackout"  # off: the camera delivers black images
    CAMERA_FREEZE = "camera_freeze"  # stuck: the camera repeats its last image
    CAMERA_OCCLUSION = "camera_occlusion"  # garbage: the fraction ``magnitude`` of the image is covered
    CLEAR = "clear"  # clear every active fault of the receiving services


POSE_FAULTS = frozenset(
    {
        FaultKind.POSE_JUMP,
        FaultKind.HEADING_JUMP,
        FaultKind.POSE_DROPOUT,
        FaultKind.POSE_FREEZE,
        FaultKind.POSE_NOISE,
        FaultKind.POSE_DELAY,
        FaultKind.POSE_CORRECTION,
    }
)
WHEEL_FAULTS = frozenset({FaultKind.WHEEL_STUCK, FaultKind.WHEEL_POWER_LOSS})
CAMERA_FAULTS = frozenset({FaultKind.CAMERA_BLACKOUT, FaultKind.CAMERA_FREEZE, FaultKind.CAMERA_OCCLUSION})


class FaultTrigger(BaseModel):
    """When a fault takes effect: now, on arrival at goal K (0-based), or at a robot time."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    type: Literal["now", "at_goal", "at_time"] = "now"
    goal_index: int | None = Field(default=None, ge=0)
    at_s: float | None = Field(default=None, ge=0.0, description="robot time, s")

    @model_validator(mode="after")
    def _check(self) -> FaultTrigger:
        if self.type == "at_goal" and self.goal_index is None:
            raise ValueError("an at_goal trigger needs goal_index")
        if self.type == "at_time" and self.at_s is None:
            raise ValueError("an at_time trigger needs at_s")
        return self


class Fault(Message):
    """A fault to inject. Pose faults go to the localization, wheel faults to the robot."""

    fault_id: str = Field(min_length=1, max_length=64)
    kind: FaultKind
    mission_id: str = Field(default="", max_length=64, description="at_goal counts this mission's goals only")
    wheel: WheelIndex | None = None
    magnitude: float | None = Field(default=None, ge=0.0, description="m, rad or s by kind")
    duration_s: float | None = Field(default=None, gt=0.0, description="robot time; None = until cleared")
    trigger: FaultTrigger = FaultTrigger()

    @model_validator(mode="after")
    def _check(self) -> Fault:
        if self.kind in WHEEL_FAULTS and self.wheel is None:
            raise ValueError(f"{self.kind.value} needs a wheel index 0-3")
        if self.kind not in WHEEL_FAULTS and self.wheel is not None:
            raise ValueError(f"{self.kind.value} takes no wheel index")
        return self


class FaultEvent(Message):
    """Reported by the service that applied (or cleared) a fault."""

    fault_id: str = Field(max_length=64)
    kind: FaultKind
    action: Literal["armed", "applied", "cleared"]
    service: str = Field(max_length=32)


class Telemetry(Message):
    """Actuator tracking summary at 20 Hz for the dashboard: body reference against measurement."""

    v_ref_mps: float
    omega_ref_radps: float
    v_meas_mps: float
    omega_meas_radps: float
    wheel_speed_mps: FourFloats
    u: FourFloats
    chi_hat: FourFloats


TOPIC_MODELS: dict[Topic, type[Message]] = {
    Topic.WHEEL_STATE: WheelState,
    Topic.WHEEL_CMD: WheelCmd,
    Topic.CLOCK: Clock,
    Topic.TRUTH: Truth,
    Topic.POSE: Pose,
    Topic.REFERENCE: Reference,
    Topic.COMMAND: Command,
    Topic.MISSION_GOAL: MissionGoal,
    Topic.MISSION_CONTROL: MissionControl,
    Topic.ACTIVE_GOAL: ActiveGoal,
    Topic.SUPERVISOR: SupervisorState,
    Topic.TRANSITION: Transition,
    Topic.GOAL_EVENT: GoalEvent,
    Topic.FAULT: Fault,
    Topic.FAULT_EVENT: FaultEvent,
    Topic.TELEMETRY: Telemetry,
}

M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    """Serialize a message for the bus: the bytes of ``msg.model_dump_json()``.

    The model's serializer is called directly: ``model_dump_json`` is the same call behind a keyword layer
    and returns a str that would be encoded again, half a microsecond per message on every put.
    """
    return msg.__pydantic_serializer__.to_json(msg)


def decode(model: type[M], payload: bytes) -> M:
    """Parse and validate a payload; raise :class:`MessageError` saying what was wrong.

    Full validation, the model's validator called directly (``model_validate_json`` with its defaults is
    the same call behind a keyword layer).
    """
    try:
        msg: M = model.__pydantic_validator__.validate_json(payload)
        return msg
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "<root>"
        raise MessageError(f"{model.__name__}: {where}: {first.get('msg', 'invalid')}") from exc


def decode_topic(topic: Topic, payload: bytes) -> Message:
    """Parse a payload with the model of its topic."""
    model = TOPIC_MODELS.get(topic)
    if model is None:
        raise MessageError(f"topic {topic.value} has no JSON message model")
    return decode(model, payload)
