"""The safety supervisor's state machine (paper's section 3.3, table 11), pure: no bus, no clock.

Every T_s of robot time the supervisor gets the latest pose and planner reference and decides the command
for the actuator:

==============  ==========================================================================================
mode            command
==============  ==========================================================================================
RUN             the planner's reference (v, omega)
WARNING         the reference scaled down while rho = E / O >= rho_warn (linearly to ``warn_scale_min`` at
                E = O - eps_s)
BRAKE           the paper's braking profile: v_{k+1} = sat(v_k - a_v^b T_s, 0, v_k),
                omega_{k+1} = sign(omega_k) max(0, |omega_k| - a_omega^b T_s), from the last command
SAFE_RETURN     the planner's reference towards the safe site (latched until an operator acknowledges)
==============  ==========================================================================================

Transitions (each with a reason code; guards are checked in this order while a mission is active):

| from | to | guard | reason |
|---|---|---|---|
| RUN, WARNING, SAFE_RETURN | BRAKE | pose jump > dp_max between frames | pose_jump |
| RUN, WARNING, SAFE_RETURN | BRAKE | heading jump > dtheta_max | heading_jump |
| RUN, WARNING, SAFE_RETURN | BRAKE | the pose repeats exactly while moving (frozen) | pose_frozen |
| RUN, WARNING, SAFE_RETURN | BRAKE | no valid pose (valid and tracking OK) for > T_lost | pose_lost |
| RUN, WARNING, SAFE_RETURN | BRAKE | tracking LOST | tracking_lost |
| RUN, WARNING, SAFE_RETURN | BRAKE, hold | the localization's reset counter changed | localization_reset |
| RUN, WARNING, SAFE_RETURN | BRAKE | an announced correction above correction_max | correction_too_large |
| RUN, WARNING, SAFE_RETURN | (same) | announced correction within bounds: re-plan | localization_corrected |
| any | BRAKE, hold | the robot restarted (new epoch, time starts over) | robot_restart |
| any | BRAKE, hold | the supervisor restarted while a mission was running | supervisor_restart |
| any | BRAKE | the supervisor's own evaluation raised | internal_error |
| RUN, WARNING, SAFE_RETURN | BRAKE | planner, actuator or localization gone (liveliness) | process_lost |
| RUN, WARNING, SAFE_RETURN | BRAKE | no reference for > T_lost (stale stream) | reference_stale |
| RUN, WARNING, SAFE_RETURN | BRAKE | E >= O - eps_s | safety_boundary |
| RUN, WARNING | BRAKE | the goal's time budget ran out | goal_timeout |
| RUN | WARNING | rho >= rho_warn | rho_warn |
| WARNING | RUN | rho < rho_warn | rho_ok |
| BRAKE | SAFE_RETURN | at rest, no fault for T_lost, goal policy safe_return | braked_to_rest |
| BRAKE | BRAKE (hold) | at rest, no fault for T_lost, goal policy hold | holding |
| SAFE_RETURN | SAFE_RETURN | at rest within d_s (and its heading, if any) | safe_site_reached |
| SAFE_RETURN | SAFE_RETURN | at rest off d_s or the heading, or out of budget: again | safe_return_retry |
| SAFE_RETURN | BRAKE, hold | ``safe_return_attempts`` approaches failed | safe_return_failed |
| BRAKE, SAFE_RETURN | RUN | operator acknowledge (robot at rest) | acknowledged |
| RUN, WARNING | BRAKE, then RUN | operator cancel | cancelled |
| any, mission or none | BRAKE, hold | operator hold (code and words in the detail) | operator_hold |
| BRAKE (held, at rest) | what the hold interrupted | operator acknowledge | acknowledged |

Operator hold (issue 16): ``control("hold", ...)`` brakes from the last command with the paper's profile and
latches, whatever the mode, the mission (or none) and the goal policy; it never starts a safe return, and
nothing but an acknowledge of the robot at rest lifts it (a fault, a restart, a cancel or a new mission do
not: a cancel and a mission are refused while it holds, and :meth:`Supervisor.snapshot` keeps it over a
supervisor restart). The acknowledge returns to what the hold interrupted (:class:`HoldRecord`):

| held in | acknowledge |
|---|---|
| RUN or WARNING towards goal k | RUN towards goal k again (a new segment from where the robot stopped) |
| SAFE_RETURN on the way home | SAFE_RETURN to the safe site again (the fault's latch stays); see below |
| BRAKE, or SAFE_RETURN at the safe site | BRAKE, ``holding``: the earlier latch waits for its acknowledge |
| a cancel's brake | the cancel ends (RUN, no mission) |
| no goal (idle, or the mission complete) | RUN, idle (a complete mission stays loaded and watched) |

The goal the hold stopped is neither aborted nor reached: the hold only pauses it. A localization reset or
a robot restart during a hold on the way home puts the safe site in an old frame: its acknowledge then
holds (``holding``) instead of returning, as those faults do.

Corrections (issue 11): the localization announces a loop closure, relocalization or map merge in the
``Pose`` that carries it (its ``corrections`` counter changes, ``correction_m`` / ``correction_rad`` give the
size). Within ``correction_max_m`` / ``correction_max_rad`` the supervisor accepts it: the frame-to-frame
jump may then be as large as the announced correction plus dp_max (dtheta_max), the segment and its safety
circle are re-opened from the corrected pose (the planner steers from it anyway), and the transition log says
``localization_corrected``. A larger announced correction brakes (``correction_too_large``); a jump beyond
what was announced, or any jump without an announcement, brakes as the paper's fault requires.

Parking heading (issue 11): a safe site may name ``heading_rad``. The target then carries it with the
supervisor's ``heading_tol_rad``; the planner turns in place there once within d_s, and the site counts as
reached only when the planner reports rest *and* the pose is within d_s and within ``heading_tol_rad`` of the
heading (else ``safe_return_retry``, as for a rest outside d_s). Its return budget has a second half turn.
A correction announced during the turn re-plans as above; resting outside d_s after it re-approaches.

Progress (issue 12): every goal has a time budget, ``goal_time_factor`` x (segment length / v_max + pi /
omega_max) + ``goal_time_margin_s`` of robot time; a goal that outlives it brakes (``goal_timeout``) and ends
in the mission's failure policy. The safe return re-approaches a site the robot came to rest outside d_s of
(or whose budget ran out) up to ``safe_return_attempts`` times, then brakes and holds with
``safe_return_failed``: a robot never waits silently.

A localization reset, a robot restart and a supervisor restart always hold (whatever the failure policy):
the safe site is a position in the old frame, and returning to it in a new one would drive to the wrong
place. The latch and the mission survive a supervisor restart through :meth:`Supervisor.snapshot` /
:meth:`Supervisor.restore` (the node persists the snapshot; README "Fail safe").

After the last goal the mission stays loaded: a localization fault then still brakes and sends the robot
to the safe site (the paper injects its fault on arrival at the last goal); an acknowledge there ends it.

Brake latches: normal goal-reaching resumes only after an acknowledge, and then at the goal after the one
that was aborted. Segment geometry follows the paper with the start reset at each goal: the safety circle of a
segment is centred at the midpoint of segment start and goal with radius O = zeta + half the segment length;
E is the distance of the measured position from that centre.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from shared.geometry import safety_circle, wrap_pi
from shared.messages import (
    DEFAULT_GOAL_TOL_M,
    DEFAULT_HEADING_TOL_RAD,
    WORLD_LIMIT_M,
    FailurePolicy,
    GoalSpec,
    MissionGoal,
    Mode,
    PlannerChoice,
    Point,
    Reason,
)
from shared.params import PlannerParams, SupervisorParams

REQUIRED_SERVICES = ("planner", "actuator", "localization")
LOCALIZATION_FAULTS = frozenset(
    {
        Reason.POSE_JUMP,
        Reason.HEADING_JUMP,
        Reason.POSE_FROZEN,
        Reason.POSE_LOST,
        Reason.TRACKING_LOST,
        Reason.LOCALIZATION_RESET,
        Reason.CORRECTION_TOO_LARGE,
    }
)
# Faults after which the old frame cannot be trusted: brake and hold, never a return to the safe site.
HOLD_FAULTS = frozenset({Reason.LOCALIZATION_RESET, Reason.ROBOT_RESTART, Reason.SUPERVISOR_RESTART})
# Brakes that end in a hold under their own reason (never replaced by ``holding``).
_OWN_HOLD = frozenset({Reason.HOLDING, Reason.SAFE_RETURN_FAILED})
# The paper planner's v_max and omega_max (table 3), for the goal time budget when none are given.
PAPER_LIMITS = (PlannerParams().v_max_mps, PlannerParams().omega_max_radps)
Fault = tuple[Reason, str]
SNAPSHOT_VERSION = 1  # a hold ("hold") was added later as an optional key: version-1 files still restore


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _clamp_world(value: float) -> float:
    return min(WORLD_LIMIT_M, max(-WORLD_LIMIT_M, value)) if math.isfinite(value) else 0.0


class SupervisorConfigError(ValueError):
    """Parameters that break the supervisor's guarantees (e.g. the guard band)."""


class MissionRejected(ValueError):
    """A mission or control request the supervisor cannot take in its current state."""


def check_guard_band(p: SupervisorParams) -> None:
    """The paper's condition eps_s > zeta_msr T_s (eq. 14): E cannot cross O between two evaluations.

    zeta_msr bounds the measured pose rate, but nothing enforces it between two evaluations: what is
    enforced is the pose-jump check, dp_max per frame (2 m/s at the paper's values). So the guard band must
    also hold a whole accepted step, eps_s >= dp_max: then E(t_k) < O - eps_s and one accepted pose give
    E(t_k+1) < O, whatever the pose rate (the paper's values meet it with equality, 0.10 m each).
    """
    if not p.eps_s_m > p.zeta_msr_mps * p.T_s:
        raise SupervisorConfigError(
            f"guard band eps_s = {p.eps_s_m} m must exceed zeta_msr * T_s = {p.zeta_msr_mps * p.T_s:.4f} m"
        )
    if p.dp_max_m > p.eps_s_m:
        raise SupervisorConfigError(
            f"guard band eps_s = {p.eps_s_m} m must hold the largest accepted pose step dp_max = "
            f"{p.dp_max_m} m: a step the pose-jump check lets through could cross O in one evaluation"
        )


@dataclass(frozen=True)
class PoseSample:
    x_m: float
    y_m: float
    theta_rad: float
    valid: bool = True
    tracking: str = "OK"  # shared.messages.TrackingState value
    resets: int = 0  # the localization's map-reset counter
    corrections: int = 0  # the localization's announced-correction counter
    correction_m: float = 0.0  # size of its last announced correction
    correction_rad: float = 0.0

    @property
    def usable(self) -> bool:
        """A pose the supervisor may steer by: valid and tracked."""
        return self.valid and self.tracking == "OK"


@dataclass(frozen=True)
class RefSample:
    v_mps: float
    omega_radps: float
    valid: bool = True
    goal_reached: bool = False
    mission_id: str = ""
    goal_index: int = -1
    attempt: int = 0  # the approach of the goal this reference is for


@dataclass(frozen=True)
class GoalTarget:
    """What the planner should pursue (``active`` False: hold still)."""

    active: bool
    mission_id: str = ""
    goal_index: int = -1
    x_m: float = 0.0
    y_m: float = 0.0
    goal_tol_m: float = DEFAULT_GOAL_TOL_M
    is_safe_site: bool = False
    attempt: int = 0  # re-approaches of the same goal (the planner restarts it when this changes)
    planner: PlannerChoice | None = None
    heading_rad: float | None = None  # the safe site's parking heading (None: no turn)
    heading_tol_rad: float = DEFAULT_HEADING_TOL_RAD


@dataclass(frozen=True)
class HoldRecord:
    """An operator hold in force, and what its acknowledge returns to (module docstring)."""

    code: str  # shared.messages.HoldCode
    detail: str
    stamp_s: float
    resume_index: int = -1  # the goal to drive to again (-1: none)
    returning: bool = False  # held on the way home: the return resumes
    cancelling: bool = False  # held during a cancel's brake: the cancel ends
    latched: bool = False  # latched before the hold: that latch waits for its own acknowledge
    reason: str = ""  # the reason in force before the hold

    def text(self) -> str:
        """The transition detail: the code and the operator's words."""
        return f"operator hold ({self.code})" + (f": {self.detail}" if self.detail else "")


@dataclass(frozen=True)
class TransitionRecord:
    stamp_s: float
    from_mode: Mode
    to_mode: Mode
    reason: Reason
    detail: str
    mission_id: str
    goal_index: int


@dataclass(frozen=True)
class GoalRecord:
    """A goal that was reached or aborted (the safe site has goal_index -1)."""

    stamp_s: float
    mission_id: str
    goal_index: int
    goal: Point
    final: Point | None  # None when no pose was ever received
    error_m: float | None
    status: str  # reached | aborted


@dataclass(frozen=True)
class Decision:
    """The outcome of one evaluation."""

    v_mps: float
    omega_radps: float
    E_m: float
    O_m: float
    mode: Mode
    transitions: list[TransitionRecord]
    goals: list[GoalRecord]
    target_changed: bool


@dataclass
class _Segment:
    start: tuple[float, float]
    goal: tuple[float, float]
    center: tuple[float, float]
    O_m: float


@dataclass
class Supervisor:
    """The supervisor core. Feed it with :meth:`load_mission`, :meth:`control` and :meth:`step`."""

    params: SupervisorParams
    # The planner's (v_max, omega_max): the goal time budget is computed from them.
    limits: tuple[float, float] = PAPER_LIMITS
    mode: Mode = Mode.RUN
    reason: Reason = Reason.IDLE
    latched: bool = False
    mission: MissionGoal | None = None
    goal_index: int = -1
    goals_done: int = 0
    target: GoalTarget = field(default_factory=lambda: GoalTarget(active=False))
    segment: _Segment | None = None
    last_pose: PoseSample | None = None
    last_valid_s: float | None = None
    last_ref_s: float | None = None
    last_cmd: tuple[float, float] = (0.0, 0.0)
    brake_cmd: tuple[float, float] = (0.0, 0.0)
    aborted_index: int = -1
    cancelling: bool = False
    at_safe_site: bool = False
    completed: bool = False
    clean_since_s: float | None = None
    force_hold: bool = False  # the fault of the current brake forbids a return (HOLD_FAULTS)
    last_resets: int | None = None
    last_corrections: int | None = None
    announced: tuple[float, float] | None = None  # an announced correction not yet seen on a usable pose
    corrected: str | None = None  # an accepted correction to act on in this step (its detail)
    deadline_s: float | None = None  # robot time the active goal's budget runs out
    return_attempts: int = 0  # re-approaches of the safe site in this return
    hold: HoldRecord | None = None  # an operator hold in force: only an acknowledge lifts it
    E_m: float = 0.0
    O_m: float = 1.0
    _pending: list[TransitionRecord] = field(default_factory=list)
    _records: list[GoalRecord] = field(default_factory=list)
    _target_changed: bool = False
    _last_step_s: float | None = None  # robot time of the last evaluation
    _step_dt_s: float = 0.05  # robot time the current evaluation's braking step covers (set by step)

    def __post_init__(self) -> None:
        self._step_dt_s = self.params.T_s
        check_guard_band(self.params)
        self.O_m = self.params.zeta_m

    # -- operator inputs ---------------------------------------------------------------------------

    def load_mission(self, mission: MissionGoal, now_s: float) -> None:
        """Start a new goal sequence (replacing one in progress); refused while latched."""
        if self.hold is not None:
            raise MissionRejected("an operator hold is in force: acknowledge it first")
        if self.latched:
            raise MissionRejected("the supervisor is latched after a brake: acknowledge first")
        if self.mode == Mode.BRAKE:
            raise MissionRejected("the robot is braking: wait until it has stopped")
        self.mission = mission
        # The reference watch starts over with the mission: a planner that never answers is stale T_lost
        # after the mission starts; one with nothing to answer before it (no poses yet, as on a slow link
        # while the localization connects) is not a fault of this mission. Measured behind a 50 ms relay:
        # "no planner reference for 14.60 s" braked the mission 0.2 s after it loaded.
        self.last_ref_s = now_s
        self.goals_done = 0
        self.aborted_index = -1
        self.at_safe_site = False
        self.cancelling = False
        # A completed earlier mission must leave nothing behind: its "completed" made an acknowledge of the
        # next mission end it instead of resuming after the aborted goal (found 2026-12-18, tested).
        self.completed = False
        loaded = f"{mission.mission_id}: {_count(len(mission.goals), 'goal')}"
        self._transition(now_s, self.mode, Reason.MISSION_LOADED, loaded)
        self._start_goal(mission.start_index, now_s)

    def control(
        self, op: str, mission_id: str, now_s: float, code: str = "operator", detail: str = ""
    ) -> None:
        """Operator ``cancel`` or ``acknowledge`` for mission ``mission_id``, or ``hold`` (any mission).

        ``code`` and ``detail`` say why a hold was asked for. A hold is never refused.
        """
        if op == "hold":
            self._hold(now_s, code, detail)
            return
        if self.hold is not None:
            current = self.mission.mission_id if self.mission is not None else ""
            if mission_id != current:
                raise MissionRejected(
                    f"mission {mission_id!r} is not the supervisor's current mission ({current!r} is held)"
                )
            if op != "acknowledge":
                raise MissionRejected(f"an operator hold is in force: acknowledge it before a {op}")
            if self.brake_cmd != (0.0, 0.0):
                raise MissionRejected("the robot is still braking: acknowledge the hold once it has stopped")
            self._release(now_s)
            return
        if self.mission is None and op == "acknowledge" and self.latched and not mission_id:
            # A latch with no mission left (e.g. a fault just after a cancel): nothing to resume, but it must
            # not be a dead end. The robot must be at rest.
            if self.mode == Mode.BRAKE and self.brake_cmd != (0.0, 0.0):
                raise MissionRejected("the robot is still braking: acknowledge once it has stopped")
            self.latched = self.force_hold = self.at_safe_site = False
            self._transition(now_s, Mode.RUN, Reason.ACKNOWLEDGED, "no mission to resume: idle")
            return
        if self.mission is None or mission_id != self.mission.mission_id:
            raise MissionRejected(f"mission {mission_id!r} is not the supervisor's current mission")
        if op == "acknowledge":
            resting = (self.mode == Mode.BRAKE and self.brake_cmd == (0.0, 0.0)) or (
                self.mode == Mode.SAFE_RETURN and self.at_safe_site
            )
            if not self.latched or not resting:
                raise MissionRejected("nothing to acknowledge: acknowledge a latched, stopped robot")
            self.latched = False
            self.at_safe_site = False
            self.force_hold = False
            self._transition(
                now_s, Mode.RUN, Reason.ACKNOWLEDGED, f"resuming after goal {self.aborted_index}"
            )
            self._start_goal(len(self.mission.goals) if self.completed else self.aborted_index + 1, now_s)
        elif op == "cancel":
            if self.mode == Mode.BRAKE and not self.latched:
                return
            # Ends at once only when the robot is at rest (at the safe site, or braked and holding); a robot
            # still driving home brakes with the paper's profile first (_after_brake ends the cancel).
            # brake_cmd is not the test: it stays (0, 0) from the brake before the return started.
            if self.latched and (self.at_safe_site or self.last_cmd == (0.0, 0.0)):
                self.latched = False
                self.force_hold = False
                self._set_target(GoalTarget(active=False))
                self._transition(now_s, Mode.RUN, Reason.CANCELLED, "mission cancelled while latched")
                self.mission = None
                self.completed = False  # nothing is watched after a cancel
                return
            self.cancelling = True
            self._brake(now_s, Reason.CANCELLED, "operator cancel", latch=False)
        else:
            raise MissionRejected(f"unknown mission control {op!r}")

    def robot_restarted(self, now_s: float) -> None:
        """The robot's time started over (a new epoch): forget every stamp, and if a mission is loaded,
        brake and hold (its frame is new; its watchdog has stopped it, so the brake starts at rest)."""
        self.last_pose = None
        self.last_valid_s = None
        self.last_ref_s = None
        self._last_step_s = None
        self.clean_since_s = None
        self.last_resets = None
        self.segment = None
        self.last_cmd = (0.0, 0.0)
        if self.mission is not None and not self.completed and not self.cancelling:
            if self.mode != Mode.BRAKE or not self.latched:
                self._brake(now_s, Reason.ROBOT_RESTART, "robot time started over with a new epoch")
            self.force_hold = True
        self.brake_cmd = (0.0, 0.0)

    def internal_fault(self, now_s: float, detail: str) -> None:
        """The node caught an exception of this core: brake (latched while a mission is loaded)."""
        if self.mode == Mode.BRAKE and self.reason == Reason.INTERNAL_ERROR:
            return
        if self.hold is not None:
            # Braking and latched already: the hold (and its reason, which the mission follows) stays; the
            # node logs and counts the error and publishes its own brake command.
            return
        self._brake(now_s, Reason.INTERNAL_ERROR, detail[:200], latch=self.mission is not None)

    def snapshot(self) -> dict[str, Any]:
        """What must survive a restart of the supervisor process (JSON-serializable)."""
        return {
            "version": SNAPSHOT_VERSION,
            "mission": self.mission.model_dump(mode="json") if self.mission is not None else None,
            "mode": self.mode.value,
            "reason": self.reason,
            "latched": self.latched,
            "goal_index": self.goal_index,
            "goals_done": self.goals_done,
            "aborted_index": self.aborted_index,
            "completed": self.completed,
            "at_safe_site": self.at_safe_site,
            "force_hold": self.force_hold,
            "cancelling": self.cancelling,
            "hold": dataclasses.asdict(self.hold) if self.hold is not None else None,
        }

    @classmethod
    def restore(
        cls,
        params: SupervisorParams,
        snap: dict[str, Any],
        now_s: float = 0.0,
        limits: tuple[float, float] = PAPER_LIMITS,
    ) -> Supervisor:
        """A supervisor resumed from :meth:`snapshot`.

        A latch stays latched (in Brake at rest, or at the safe site); a mission that was running unlatched
        is braked and held with reason ``supervisor_restart`` (the segment and the speed it had are gone;
        the actuator ramps the robot down from what it applied); a completed or absent mission starts idle.
        An operator hold stays in force, with or without a mission (its ``operator_hold`` transition is
        repeated after ``restored``).
        """
        if snap.get("version") != SNAPSHOT_VERSION:
            raise ValueError(f"snapshot version {snap.get('version')!r}, expected {SNAPSHOT_VERSION}")
        sup = cls(params, limits)
        held = snap.get("hold")
        hold = HoldRecord(**held) if isinstance(held, dict) else None
        mission = snap.get("mission")
        if mission is None:
            if hold is not None:
                sup.mode, sup.latched = Mode.BRAKE, True
                sup._transition(now_s, Mode.BRAKE, Reason.RESTORED, "operator hold restored")
                sup._restore_hold(now_s, hold)
            return sup
        sup.mission = MissionGoal.model_validate(mission)
        sup.goals_done = int(snap["goals_done"])
        sup.aborted_index = int(snap["aborted_index"])
        sup.completed = bool(snap["completed"])
        sup.goal_index = int(snap["goal_index"])
        sup.force_hold = bool(snap["force_hold"])
        mid = sup.mission.mission_id
        if snap["latched"]:
            sup.latched = True
            sup.mode = Mode(snap["mode"])
            sup.reason = Reason(snap["reason"])
            sup.at_safe_site = bool(snap["at_safe_site"])
            if sup.mode == Mode.SAFE_RETURN and not sup.at_safe_site:
                # The return was under way: stop, and hold (its segment is gone).
                sup.mode = Mode.RUN
                sup._brake(now_s, Reason.SUPERVISOR_RESTART, "restarted during the safe return")
            elif sup.mode != Mode.SAFE_RETURN:
                sup.mode = Mode.BRAKE
                if sup.reason == Reason.BRAKED_TO_REST:
                    sup.reason = Reason.HOLDING
            sup.target = GoalTarget(active=False, mission_id=mid, is_safe_site=sup.at_safe_site)
            sup._transition(now_s, sup.mode, Reason.RESTORED, f"latched state of mission {mid} restored")
        elif sup.completed or snap.get("cancelling"):
            sup.completed = True
            sup.target = GoalTarget(active=False, mission_id=mid)
            sup._transition(now_s, sup.mode, Reason.RESTORED, f"completed mission {mid} restored")
        else:
            sup._brake(now_s, Reason.SUPERVISOR_RESTART, f"restarted while mission {mid} was running")
        sup.brake_cmd = (0.0, 0.0)
        if hold is not None:
            sup._restore_hold(now_s, hold)
        return sup

    def _restore_hold(self, now_s: float, hold: HoldRecord) -> None:
        # Whatever the rest of the snapshot said: held is braked, latched and at rest (the actuator ramped
        # the robot down while no supervisor ran).
        self.hold = hold
        self.mode, self.latched, self.brake_cmd = Mode.BRAKE, True, (0.0, 0.0)
        self._transition(now_s, Mode.BRAKE, Reason.OPERATOR_HOLD, f"{hold.text()} (restored)")

    # -- evaluation --------------------------------------------------------------------------------

    def step(
        self,
        now_s: float,
        pose: PoseSample | None,
        ref: RefSample | None,
        missing: frozenset[str] = frozenset(),
    ) -> Decision:
        """One evaluation at robot time ``now_s``; ``missing`` lists required services that are gone."""
        p = self.params
        # The braking profile steps by the robot time since the last evaluation, one T_s to three: a
        # frame whose pose never came (the real-time localization skips a pair it cannot start in time)
        # must not slow the paper's deceleration down. In lockstep every step is one T_s, as before.
        last = self._last_step_s
        self._step_dt_s = p.T_s if last is None else min(3.0 * p.T_s, max(p.T_s, now_s - last))
        self._last_step_s = now_s
        fault = self._check_localization(now_s, pose)
        if ref is not None:
            self.last_ref_s = now_s
        elif self.last_ref_s is None:
            self.last_ref_s = now_s  # none ever: the watch starts now, as for the pose (_check_localization)
        elif now_s - self.last_ref_s > p.T_lost_s and fault is None:
            fault = (Reason.REFERENCE_STALE, f"no planner reference for {now_s - self.last_ref_s:.2f} s")
        if fault is None and missing:
            fault = (Reason.PROCESS_LOST, "gone: " + ", ".join(sorted(missing)))
        if fault is not None and fault[0] in HOLD_FAULTS and self.mission is not None:
            # Whatever the mode (a reset while braking too): the old frame's safe site is unreachable.
            self.force_hold = True
        if self.corrected is not None:
            detail, self.corrected = self.corrected, None
            if self.target.active and self.mode in (Mode.RUN, Mode.WARNING, Mode.SAFE_RETURN):
                # Re-plan from the corrected pose: a new segment (and safety circle) from where the robot
                # now is; the goal and the safe site stay where they are in the map.
                self.segment = None
            self._transition(now_s, self.mode, Reason.LOCALIZATION_CORRECTED, detail)
        self._update_geometry(now_s)
        rho = self.E_m / self.O_m
        active = self.mission is not None and self.target.active
        overdue = (
            active
            and fault is None
            and self.deadline_s is not None
            and now_s > self.deadline_s
            and self.mode in (Mode.RUN, Mode.WARNING, Mode.SAFE_RETURN)
        )
        # Nothing moves the robot without an active goal, whatever the planner says.
        has_ref = ref is not None and ref.valid and active
        v_ref, w_ref = (ref.v_mps, ref.omega_radps) if ref is not None and has_ref else (0.0, 0.0)
        v, w = 0.0, 0.0

        # A completed mission stays loaded and watched: a localization fault at the last goal still sends the
        # robot home (the paper injects its fault on arrival at the last goal). Lost processes or stale
        # streams only matter while there is a goal to pursue.
        watched = active or (self.completed and fault is not None and fault[0] in LOCALIZATION_FAULTS)
        entered = False
        if self.mode in (Mode.RUN, Mode.WARNING, Mode.SAFE_RETURN) and watched and fault is not None:
            self._brake(now_s, *fault)
            entered = True
        elif overdue and self.mode == Mode.SAFE_RETURN:
            entered = self._retry_return(now_s, f"the return's budget ran out at {now_s:.2f} s")
        elif overdue:
            budget = self._budget_s()
            self._brake(now_s, Reason.GOAL_TIMEOUT, f"goal {self.goal_index} not reached in {budget:.1f} s")
            entered = True
        elif (
            self.mode in (Mode.RUN, Mode.WARNING, Mode.SAFE_RETURN)
            and active
            and (self.E_m >= self.O_m - p.eps_s_m)
        ):
            limit = self.O_m - p.eps_s_m
            self._brake(now_s, Reason.SAFETY_BOUNDARY, f"E = {self.E_m:.3f} m >= O - eps_s = {limit:.3f} m")
            entered = True

        if self.mode == Mode.BRAKE:
            v, w = self._brake_profile()
            # Leave Brake once the command is at rest and the streams have been clean for T_lost: a glitch
            # that reverts (a transient jump) is then absorbed here, and a persisting fault (a lost pose or
            # planner would make the return itself unsafe) keeps the robot braked.
            if entered or fault is not None:
                self.clean_since_s = None
            elif self.brake_cmd == (0.0, 0.0) and self.clean_since_s is None:
                self.clean_since_s = now_s
            settled = self.clean_since_s is not None and now_s - self.clean_since_s >= p.T_lost_s - 1e-9
            if settled and self.reason not in _OWN_HOLD and self.hold is None:
                self._after_brake(now_s)
        elif self.mode in (Mode.RUN, Mode.WARNING):
            if active and rho >= p.rho_warn and self.mode == Mode.RUN:
                self._transition(now_s, Mode.WARNING, Reason.RHO_WARN, f"rho = {rho:.3f}")
            elif self.mode == Mode.WARNING and (rho < p.rho_warn or not active):
                self._transition(now_s, Mode.RUN, Reason.RHO_OK, f"rho = {rho:.3f}")
            scale = self._warn_scale(rho) if self.mode == Mode.WARNING else 1.0
            v, w = scale * v_ref, scale * w_ref
            if active and ref is not None and self._reached(ref):
                self._goal_reached(now_s, pose)
        elif self.mode == Mode.SAFE_RETURN:
            scale = self._warn_scale(rho) if rho >= p.rho_warn else 1.0
            v, w = scale * v_ref, scale * w_ref
            if active and ref is not None and self._reached(ref) and pose is not None:
                d = math.hypot(pose.x_m - self.target.x_m, pose.y_m - self.target.y_m)
                heading = self.target.heading_rad
                turn = 0.0 if heading is None else abs(wrap_pi(pose.theta_rad - heading))
                if d <= p.d_s_m and turn <= self.target.heading_tol_rad:
                    self._safe_site_reached(now_s, pose, d, None if heading is None else turn)
                elif d > p.d_s_m:
                    self._retry_return(now_s, f"at rest {d:.3f} m from the safe site (d_s = {p.d_s_m} m)")
                else:
                    self._retry_return(
                        now_s,
                        f"at rest {turn:.3f} rad from the parking heading "
                        f"(tolerance {self.target.heading_tol_rad} rad)",
                    )
            if self.mode == Mode.BRAKE:  # the return failed for good: ramp down from here
                v, w = self._brake_profile()

        self.last_cmd = (v, w)
        decision = Decision(
            v, w, self.E_m, self.O_m, self.mode, self._pending, self._records, self._target_changed
        )
        self._pending, self._records, self._target_changed = [], [], False
        return decision

    def flush(self) -> Decision:
        """Transitions and goal changes made outside :meth:`step` (mission load, control)."""
        cmd_v, cmd_w = self.last_cmd
        decision = Decision(
            cmd_v, cmd_w, self.E_m, self.O_m, self.mode, self._pending, self._records, self._target_changed
        )
        self._pending, self._records, self._target_changed = [], [], False
        return decision

    # -- internals ---------------------------------------------------------------------------------

    def _check_localization(self, now_s: float, pose: PoseSample | None) -> Fault | None:
        p = self.params
        fault: Fault | None = None
        if pose is not None:
            if self.last_resets is not None and pose.resets != self.last_resets:
                # A new map frame: the last pose, the segment and the safe site are in the old one.
                self.last_resets = pose.resets
                self.last_corrections = pose.corrections
                self.announced = None
                self.last_pose = None
                self.last_valid_s = now_s
                return (Reason.LOCALIZATION_RESET, f"localization reset counter {pose.resets}: new frame")
            self.last_resets = pose.resets
            if self.last_corrections is not None and pose.corrections != self.last_corrections:
                # Announced in this message; judged on the first usable pose (it may come with the
                # relocalization that follows a loss).
                self.announced = (pose.correction_m, pose.correction_rad)
            self.last_corrections = pose.corrections
            if pose.tracking == "LOST":
                fault = (Reason.TRACKING_LOST, "the localization reports tracking LOST")
        if pose is not None and pose.usable:
            last = self.last_pose
            allow_m, allow_rad = p.dp_max_m, p.dtheta_max_rad
            accepted: str | None = None
            if self.announced is not None:
                size_m, size_rad = self.announced
                self.announced = None
                if size_m > p.correction_max_m or size_rad > p.correction_max_rad:
                    fault = (
                        Reason.CORRECTION_TOO_LARGE,
                        f"announced correction {size_m:.3f} m / {size_rad:.3f} rad exceeds "
                        f"{p.correction_max_m} m / {p.correction_max_rad} rad",
                    )
                else:
                    allow_m, allow_rad = allow_m + size_m, allow_rad + size_rad
                    accepted = f"announced correction {size_m:.3f} m / {size_rad:.3f} rad"
            if last is not None and fault is None:
                jump = math.hypot(pose.x_m - last.x_m, pose.y_m - last.y_m)
                turn = abs(wrap_pi(pose.theta_rad - last.theta_rad))
                if jump > allow_m:
                    fault = (Reason.POSE_JUMP, f"{jump:.3f} m between frames")
                elif turn > allow_rad:
                    fault = (Reason.HEADING_JUMP, f"{turn:.3f} rad between frames")
                elif jump == 0.0 and turn == 0.0 and self._moving():
                    fault = (
                        Reason.POSE_FROZEN,
                        "the pose repeats exactly while the robot is commanded to move",
                    )
            if accepted is not None and fault is None:
                self.corrected = accepted
            self.last_pose = pose
            self.last_valid_s = now_s
        if self.last_valid_s is None:
            self.last_valid_s = now_s
        elif fault is None and now_s - self.last_valid_s > p.T_lost_s:
            fault = (Reason.POSE_LOST, f"no valid pose for {now_s - self.last_valid_s:.2f} s")
        return fault

    def _moving(self) -> bool:
        # A real estimator can repeat itself on a robot at rest; a repeat while moving is a stuck stream.
        v, w = self.last_cmd
        return abs(v) > 0.01 or abs(w) > 0.005

    def _update_geometry(self, now_s: float) -> None:
        seg, pose = self.segment, self.last_pose
        if seg is None and pose is not None and self.target.active:
            self._open_segment((pose.x_m, pose.y_m), now_s)
            seg = self.segment
        if seg is None or pose is None:
            self.E_m, self.O_m = 0.0, self.params.zeta_m
            return
        self.E_m = math.hypot(pose.x_m - seg.center[0], pose.y_m - seg.center[1])
        self.O_m = seg.O_m

    def _open_segment(self, start: tuple[float, float], now_s: float) -> None:
        goal = (self.target.x_m, self.target.y_m)
        cx, cy, radius = safety_circle(start[0], start[1], goal[0], goal[1], self.params.zeta_m)
        self.segment = _Segment(start, goal, (cx, cy), radius)
        if self.deadline_s is None:
            # The budget runs from the goal's first segment; a re-planned segment (an accepted correction)
            # keeps it, so corrections cannot extend a goal for ever.
            self.deadline_s = now_s + self._budget_s()

    def _budget_s(self) -> float:
        """The time budget of the active goal (module docstring), from its first segment's length; a safe
        site with a parking heading adds the second half turn at most that parking can need."""
        p, seg = self.params, self.segment
        if seg is None:
            return p.goal_time_margin_s
        v_max, w_max = self.limits
        length = math.hypot(seg.goal[0] - seg.start[0], seg.goal[1] - seg.start[1])
        turns = 1.0 if self.target.heading_rad is None else 2.0
        return p.goal_time_factor * (length / v_max + turns * math.pi / w_max) + p.goal_time_margin_s

    def _retry_return(self, now_s: float, why: str) -> bool:
        """Approach the safe site again, or give up after ``safe_return_attempts``; True if it braked."""
        assert self.mission is not None
        self.return_attempts += 1
        if self.return_attempts >= self.params.safe_return_attempts:
            self.force_hold = True
            self._brake(now_s, Reason.SAFE_RETURN_FAILED, f"{why}; {self.return_attempts} approaches failed")
            return True
        self._set_target(dataclasses.replace(self.target, active=True, attempt=self.return_attempts))
        self.segment = None
        self._update_geometry(now_s)
        self._transition(
            now_s, Mode.SAFE_RETURN, Reason.SAFE_RETURN_RETRY, f"{why}; approach {self.return_attempts + 1}"
        )
        return False

    def _warn_scale(self, rho: float) -> float:
        p = self.params
        rho_stop = (self.O_m - p.eps_s_m) / self.O_m
        if rho_stop <= p.rho_warn:
            return p.warn_scale_min
        frac = (rho - p.rho_warn) / (rho_stop - p.rho_warn)
        return min(1.0, max(p.warn_scale_min, 1.0 - (1.0 - p.warn_scale_min) * frac))

    def _reached(self, ref: RefSample) -> bool:
        if self.mission is None or not ref.goal_reached or ref.mission_id != self.mission.mission_id:
            return False
        return ref.goal_index == self.target.goal_index and ref.attempt == self.target.attempt

    def _policy(self) -> FailurePolicy:
        if self.mission is None:
            return FailurePolicy.SAFE_RETURN
        if 0 <= self.goal_index < len(self.mission.goals):
            own = self.mission.goals[self.goal_index].on_failure
            if own is not None:
                return own
        return self.mission.on_failure

    def _brake(self, now_s: float, reason: Reason, detail: str, latch: bool = True) -> None:
        if self.mode == Mode.SAFE_RETURN or self.target.is_safe_site:
            goal_index = -1
        else:
            goal_index = self.goal_index
            if self.hold is None:  # a held goal is paused, not aborted: its acknowledge drives to it again
                self.aborted_index = max(self.aborted_index, self.goal_index)
            if (
                self.mission is not None
                and 0 <= goal_index < len(self.mission.goals)
                and latch
                and self.hold is None
            ):
                self._record(now_s, goal_index, self.mission.goals[goal_index], "aborted")
        self.latched = self.latched or latch
        self.force_hold = self.force_hold or reason in HOLD_FAULTS
        self.brake_cmd = self.last_cmd
        # "At rest and clean for T_lost" counts from this brake: a mark left by an earlier one (before a
        # safe return) would end this brake before the profile has ramped the command down.
        self.clean_since_s = None
        self._set_target(GoalTarget(active=False, mission_id=self.mission.mission_id if self.mission else ""))
        self._transition(now_s, Mode.BRAKE, reason, detail, goal_index=goal_index)

    def _brake_profile(self) -> tuple[float, float]:
        p = self.params
        v, w = self.brake_cmd
        dt = self._step_dt_s
        dv, dw = p.a_v_b_mps2 * dt, p.a_omega_b_radps2 * dt
        # The paper's profile, written for either sign of v (the planner never reverses, but be safe).
        v = math.copysign(max(0.0, abs(v) - dv), v) if v != 0.0 else 0.0
        w = math.copysign(max(0.0, abs(w) - dw), w) if w != 0.0 else 0.0
        self.brake_cmd = (v, w)
        return v, w

    def _after_brake(self, now_s: float) -> None:
        if self.hold is not None:  # only an acknowledge ends a hold
            return
        if self.cancelling:
            # A cancel ends the mission and whatever latch it had (as a cancel at rest does).
            self.cancelling = self.latched = self.force_hold = False
            self._transition(now_s, Mode.RUN, Reason.CANCELLED, "braked to rest; mission cancelled")
            self.mission = None
            self.completed = False  # nothing is watched after a cancel
            self._set_target(GoalTarget(active=False))
            self.segment = None
            return
        if self._policy() == FailurePolicy.HOLD or self.mission is None or self.force_hold:
            self._transition(now_s, Mode.BRAKE, Reason.HOLDING, "braked to rest; waiting for acknowledge")
            return
        self._start_return(now_s, self.mission)

    def _start_return(self, now_s: float, mission: MissionGoal) -> None:
        site = mission.safe_site
        self._set_target(
            GoalTarget(
                active=True,
                mission_id=mission.mission_id,
                goal_index=-1,
                x_m=site.x,
                y_m=site.y,
                goal_tol_m=self.params.d_s_m,
                is_safe_site=True,
                planner=mission.planner,
                heading_rad=site.heading_rad,
                heading_tol_rad=self.params.heading_tol_rad,
            )
        )
        self.segment = None
        self.return_attempts = 0
        self._update_geometry(now_s)
        facing = "" if site.heading_rad is None else f", parking at {site.heading_rad:.3f} rad"
        self._transition(
            now_s,
            Mode.SAFE_RETURN,
            Reason.BRAKED_TO_REST,
            f"returning to ({site.x:.2f}, {site.y:.2f}){facing}",
        )

    def _hold(self, now_s: float, code: str, detail: str) -> None:
        """Brake and latch for an operator (module docstring, "Operator hold")."""
        if self.hold is not None:
            # Held again: the new code and words go on record; what the acknowledge returns to stays.
            self.hold = dataclasses.replace(self.hold, code=code, detail=detail)
            self._transition(now_s, Mode.BRAKE, Reason.OPERATOR_HOLD, self.hold.text())
            return
        driving = self.mission is not None and self.target.active and not self.completed
        on_goal = driving and not self.target.is_safe_site and self.mode in (Mode.RUN, Mode.WARNING)
        self.hold = HoldRecord(
            code,
            detail,
            now_s,
            resume_index=self.goal_index if on_goal else -1,
            returning=driving and self.target.is_safe_site and self.mode == Mode.SAFE_RETURN,
            cancelling=self.cancelling,
            latched=self.latched,
            reason=self.reason.value,
        )
        if self.mode != Mode.BRAKE:
            self.brake_cmd = self.last_cmd  # ramp down from what the actuator was last told
        self.latched = True
        self.clean_since_s = None
        goal_index = -1 if self.mode == Mode.SAFE_RETURN or self.target.is_safe_site else self.goal_index
        mission_id = self.mission.mission_id if self.mission is not None else ""
        self._set_target(GoalTarget(active=False, mission_id=mission_id, is_safe_site=self.at_safe_site))
        self._transition(now_s, Mode.BRAKE, Reason.OPERATOR_HOLD, self.hold.text(), goal_index=goal_index)

    def _release(self, now_s: float) -> None:
        """The acknowledge of a hold (the robot at rest): back to what the hold interrupted."""
        assert self.hold is not None
        h, self.hold = self.hold, None
        released = f"{h.text()} released"
        m = self.mission
        if m is not None and h.cancelling:
            self.latched = self.cancelling = self.force_hold = False
            self._transition(now_s, Mode.RUN, Reason.ACKNOWLEDGED, released)
            self._transition(now_s, Mode.RUN, Reason.CANCELLED, "braked to rest; mission cancelled")
            self.mission = None
            self.completed = False  # nothing is watched after a cancel
            self._set_target(GoalTarget(active=False))
            self.segment = None
            return
        if m is not None and h.returning and not self.force_hold:
            # (After a localization reset or a robot restart during the hold, the safe site is in an old
            # frame: the return stays off and the latch below waits, as for those faults themselves.)
            self._transition(now_s, Mode.SAFE_RETURN, Reason.ACKNOWLEDGED, released)
            self._start_return(now_s, m)
            return
        if m is not None and h.latched:
            # The brake (or the wait at the safe site) before the hold keeps its latch and its acknowledge.
            self._transition(now_s, Mode.BRAKE, Reason.ACKNOWLEDGED, released)
            self._transition(now_s, Mode.BRAKE, Reason.HOLDING, f"still latched ({h.reason}): acknowledge")
            return
        self.latched = self.force_hold = False
        if m is not None and h.resume_index >= 0:
            self._transition(now_s, Mode.RUN, Reason.ACKNOWLEDGED, f"{released}; goal {h.resume_index} again")
            self._start_goal(h.resume_index, now_s)
            return
        self._transition(now_s, Mode.RUN, Reason.ACKNOWLEDGED, released)
        if m is not None and self.completed:
            self._start_goal(len(m.goals), now_s)  # back to "mission complete", still watched

    def _safe_site_reached(
        self, now_s: float, pose: PoseSample, error_m: float, turn_rad: float | None = None
    ) -> None:
        assert self.mission is not None
        self.at_safe_site = True
        self._record(now_s, -1, self.mission.safe_site, "reached", pose)
        self._set_target(GoalTarget(active=False, mission_id=self.mission.mission_id, is_safe_site=True))
        facing = "" if turn_rad is None else f", {turn_rad:.3f} rad from the parking heading"
        self._transition(
            now_s,
            Mode.SAFE_RETURN,
            Reason.SAFE_SITE_REACHED,
            f"within {error_m:.3f} m{facing}; acknowledge to resume",
        )

    def _goal_reached(self, now_s: float, pose: PoseSample | None) -> None:
        assert self.mission is not None
        self._record(now_s, self.goal_index, self.mission.goals[self.goal_index], "reached", pose)
        self.goals_done += 1
        self._start_goal(self.goal_index + 1, now_s)

    def _start_goal(self, index: int, now_s: float) -> None:
        assert self.mission is not None
        self.segment = None
        if index >= len(self.mission.goals):
            self.goal_index = -1
            self.completed = True
            self._set_target(GoalTarget(active=False, mission_id=self.mission.mission_id))
            done = f"{_count(self.goals_done, 'goal')} reached"
            self._transition(now_s, Mode.RUN, Reason.MISSION_COMPLETE, done)
            return
        self.goal_index = index
        g = self.mission.goals[index]
        self._set_target(
            GoalTarget(
                active=True,
                mission_id=self.mission.mission_id,
                goal_index=index,
                x_m=g.x,
                y_m=g.y,
                goal_tol_m=g.goal_tol_m if g.goal_tol_m is not None else self.mission.goal_tol_m,
                planner=self.mission.planner,
            )
        )
        if self.last_pose is not None:
            self._open_segment((self.last_pose.x_m, self.last_pose.y_m), now_s)
        self._update_geometry(now_s)

    def _set_target(self, target: GoalTarget) -> None:
        if target != self.target:
            self.target = target
            self.deadline_s = None  # a new goal (or none): its budget starts with its first segment
            self._target_changed = True

    def _record(
        self, now_s: float, index: int, goal: Point | GoalSpec, status: str, pose: PoseSample | None = None
    ) -> None:
        assert self.mission is not None
        where = pose or self.last_pose
        # Clamped: a record must never fail to build (poses on the bus are bounded already; a core fed
        # directly is not).
        final = Point(x=_clamp_world(where.x_m), y=_clamp_world(where.y_m)) if where is not None else None
        error = math.hypot(final.x - goal.x, final.y - goal.y) if final is not None else None
        self._records.append(
            GoalRecord(now_s, self.mission.mission_id, index, Point(x=goal.x, y=goal.y), final, error, status)
        )

    def _transition(
        self, now_s: float, to: Mode, reason: Reason, detail: str = "", goal_index: int | None = None
    ) -> None:
        rec = TransitionRecord(
            now_s,
            self.mode,
            to,
            reason,
            detail,
            self.mission.mission_id if self.mission else "",
            self.goal_index if goal_index is None else goal_index,
        )
        self.mode = to
        self.reason = reason
        self._pending.append(rec)
