"""The frozen greedy planner policy (paper section 2, "a purely greedy policy is used at evaluation") and
the per-goal planner core the service runs.

:class:`GreedyPolicy` is a Q-table with its bins, actions and policy-side logic; it decides arrays of
states (training, evaluation) and, through :class:`TableController`, one state at a time (the service), both
through the one :func:`~services.planner.decision.decide`. :class:`PlannerCore` is one robot pursuing one
goal at a time: it integrates its own (v, omega) reference by equation 5 from the chosen accelerations, and
after the goal is reached brakes it to rest (:func:`~services.planner.kinematics.brake_step`), exactly as
the evaluation does. The shipped tables are :mod:`services.planner.tables` (re-exported here).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from services.planner.decision import Decision, OneDecision, decide
from services.planner.episodes import is_reached
from services.planner.errors import PlannerError
from services.planner.features import ActionGrid, Bins, goal_features, make_actions, make_bins
from services.planner.governors import goal_brake_step
from services.planner.kinematics import brake_step, omega_next, park_turn_step, speed_next
from services.planner.ops import SCALAR, VECTOR
from services.planner.policy_side import PolicySide, ZeroLock, profile_side
from services.planner.tables import (
    ARTIFACT_DIR,
    DEFAULT_PLANNER_PROFILE,
    LoadedTable,
    artifact_paths,
    find_shipped_table,
    load_qtable,
    params_fingerprint,
    planner_profile,
    save_qtable,
)
from shared.geometry import wrap_pi
from shared.messages import DEFAULT_HEADING_TOL_RAD, PlannerChoice
from shared.params import Params, PlannerParams, load_params

__all__ = [
    "ARTIFACT_DIR",
    "CHOICE_PROFILES",
    "DEFAULT_PLANNER",
    "DEFAULT_PLANNER_PROFILE",
    "BaselineController",
    "Controller",
    "Decision",
    "Goal",
    "GreedyPolicy",
    "LoadedTable",
    "OneDecision",
    "PlannerCore",
    "PlannerOutput",
    "TableController",
    "artifact_paths",
    "find_shipped_table",
    "load_controller",
    "load_policy",
    "load_qtable",
    "params_fingerprint",
    "planner_profile",
    "save_qtable",
]


class GreedyPolicy:
    """argmax_a Q(s, a) over the admissible actions, refined by the policy-side logic."""

    def __init__(self, q: npt.NDArray[Any], params: PlannerParams, side: PolicySide | None = None) -> None:
        self.params = params
        self.bins: Bins = make_bins(params)
        self.actions: ActionGrid = make_actions(params)
        if q.shape != (self.bins.n_states, self.actions.n):
            raise PlannerError(
                f"Q-table has shape {q.shape}, the profile's bins and actions need "
                f"({self.bins.n_states}, {self.actions.n})"
            )
        self.q = np.asarray(q)
        self.side = side or profile_side(params, zero_lock=ZeroLock.CLAMP)

    @property
    def governed_brake(self) -> bool:
        """The post-goal brake is the stopping governor's (:func:`governors.goal_brake_step`)."""
        return self.side.stop_governor

    def with_side(self, side: PolicySide) -> GreedyPolicy:
        return GreedyPolicy(self.q, self.params, side)

    def decide(self, d: Any, e: Any, v: Any, w: Any) -> Decision:
        """The decision for arrays of states."""
        d, e, v, w = (VECTOR.vec(x) for x in (d, e, v, w))
        return Decision(*decide(VECTOR, self.q, self.bins, self.actions, self.params, self.side, d, e, v, w))

    def decide_one(self, d: float, e: float, v: float, w: float) -> OneDecision:
        """The decision for one state, in Python floats: the same function as :meth:`decide`, identical
        field for field, without numpy's per-call overhead."""
        return OneDecision(
            *decide(SCALAR, self.q, self.bins, self.actions, self.params, self.side, d, e, v, w)
        )


def load_policy(params: Params, path: Path | None = None, side: PolicySide | None = None) -> GreedyPolicy:
    table = load_qtable(path or find_shipped_table(params), params)
    return GreedyPolicy(table.q, params.planner, side)


# --- the per-goal planner core of the service -------------------------------------------------------


@dataclass(frozen=True)
class Goal:
    mission_id: str
    goal_index: int
    x_m: float
    y_m: float
    goal_tol_m: float
    is_safe_site: bool = False
    attempt: int = 0  # a new approach to the same goal restarts it
    planner: PlannerChoice | None = None  # None: the service's default
    heading_rad: float | None = None  # the safe site's parking heading (None: rest where reached, no turn)
    heading_tol_rad: float = DEFAULT_HEADING_TOL_RAD

    @property
    def key(self) -> tuple[str, int, float, float, int, PlannerChoice | None, float | None]:
        return (
            self.mission_id,
            self.goal_index,
            self.x_m,
            self.y_m,
            self.attempt,
            self.planner,
            self.heading_rad,
        )


class Controller(Protocol):
    """What :class:`PlannerCore` runs: one decision per state, under the planner's limits (table 3)."""

    params: PlannerParams

    @property
    def governed_brake(self) -> bool: ...

    def decide_one(self, d: float, e: float, v: float, w: float) -> OneDecision: ...

    def with_goal_tol(self, goal_tol_m: float) -> Controller: ...


class TableController:
    """A Q-table planner (:class:`GreedyPolicy`) for one state at a time (:meth:`GreedyPolicy.decide_one`)."""

    def __init__(self, policy: GreedyPolicy) -> None:
        self.policy = policy
        self.params = policy.params
        self._by_tol: dict[float, TableController] = {policy.params.goal_tol_m: self}

    @property
    def governed_brake(self) -> bool:
        return self.policy.governed_brake

    def decide_one(self, d: float, e: float, v: float, w: float) -> OneDecision:
        return self.policy.decide_one(d, e, v, w)

    def with_goal_tol(self, goal_tol_m: float) -> TableController:
        """The same table with the mission's goal tolerance in its governors (the bins do not use it)."""
        if goal_tol_m not in self._by_tol:
            params = self.params.model_copy(update={"goal_tol_m": goal_tol_m})
            self._by_tol[goal_tol_m] = TableController(GreedyPolicy(self.policy.q, params, self.policy.side))
        return self._by_tol[goal_tol_m]


class BaselineController:
    """The classical move-to-pose baseline (:mod:`services.planner.baseline`) as a service planner."""

    governed_brake = False  # as in the evaluation: the plain post-goal brake

    def __init__(self, params: PlannerParams) -> None:
        from services.planner.baseline import MoveToPose  # baseline imports this module

        self.params = params
        self._mtp = MoveToPose(params)

    def decide_one(self, d: float, e: float, v: float, w: float) -> OneDecision:
        dec = self._mtp.decide([d], [e], [v], [w])
        return OneDecision(
            float(dec.a_v[0]), float(dec.a_w[0]), False, -1, -1, -1, False, False, False, False
        )

    def with_goal_tol(self, goal_tol_m: float) -> BaselineController:
        return self  # its "reached" is the core's d <= goal_tol; it has no governor


# The planner service's choices (README "Planners") and the profile whose parameters each runs with.
CHOICE_PROFILES = {
    PlannerChoice.PAPER: "paper",
    PlannerChoice.GOVERNED: "planner_governed",
    PlannerChoice.BASELINE: "paper",
}
DEFAULT_PLANNER = PlannerChoice.GOVERNED


def load_controller(choice: PlannerChoice, qtable: Path | None = None) -> Controller:
    """The controller of a planner choice, with its shipped table (or ``qtable``)."""
    params = load_params(CHOICE_PROFILES[choice])
    if choice == PlannerChoice.BASELINE:
        return BaselineController(params.planner)
    return TableController(load_policy(params, qtable))


@dataclass(frozen=True)
class PlannerOutput:
    """One reference of the planner with its diagnostics."""

    v_mps: float
    omega_radps: float
    valid: bool
    d_m: float = 0.0
    e_rad: float = 0.0
    state_index: int = -1
    action_raw: int = -1
    action_exec: int = -1
    hysteresis_active: bool = False
    zero_lock_active: bool = False
    goal_reached: bool = False  # reached and the reference is at rest
    rest_event: bool = False  # this output is the first at rest: publish the goal event now
    final_error_m: float = 0.0


class PlannerCore:
    """One robot's planner: per-goal state, the (v, omega) integrator, reached-then-brake.

    * valid pose and a goal: the policy chooses accelerations, (v, omega) follow equation 5;
    * d <= goalTol once: from then on (v, omega) brake to rest (:func:`kinematics.brake_step`, under the
      stopping governor :func:`governors.goal_brake_step`); the first output at rest has ``rest_event``;
      later ones report ``goal_reached`` with a zero reference;
    * a goal with a parking heading (the safe site's, issue 11): at rest after the brake, the robot turns in
      place (v = 0, :func:`kinematics.park_turn_step`) until the heading is within the goal's tolerance and
      omega is back at zero; only then is it at rest and reached (``rest_event``, ``goal_reached``). The
      turn steers by the measured heading every step, so an overshoot (or a correction of the pose during
      the turn) is turned back; once parked it stays parked (the supervisor re-approaches a site whose
      heading is off after that);
    * no goal, an invalid pose, or ``hold`` (supervisor braking): the output is invalid with v = omega = 0
      and the integrator brakes toward zero within the acceleration limits, so that the reference resumes
      from a speed the robot can actually have when the pose or the goal comes back.
    """

    def __init__(
        self,
        default: GreedyPolicy | Controller,
        choices: dict[PlannerChoice, Controller] | None = None,
    ) -> None:
        self.default: Controller = TableController(default) if isinstance(default, GreedyPolicy) else default
        self.choices = dict(choices or {})
        self.controller: Controller = self.default
        self.p = self.default.params
        self.goal: Goal | None = None
        self.v = 0.0
        self.w = 0.0
        self.reached = False
        self.at_rest_reported = False
        self.parked = False  # the parking turn is done (goals without a heading never turn)

    def set_goal(self, goal: Goal | None) -> bool:
        """Pursue ``goal`` (None: hold still). Returns True when the goal changed and per-goal state reset."""
        old = self.goal
        changed = (old is not None) if goal is None else (old is None or old.key != goal.key)
        # The controller first: a goal naming a planner this core lacks raises before anything changes, so
        # the core never pursues a new goal with the old goal's controller.
        controller = self._controller_for(goal) if changed else self.controller
        self.goal = goal
        if changed:
            self.reached = False
            self.at_rest_reported = False
            self.parked = False
            self.controller = controller
            self.p = controller.params
        return changed

    def _controller_for(self, goal: Goal | None) -> Controller:
        """The goal's planner (the default when it names none) with the goal's tolerance in its governors,
        so that the stopping governor and "reached" use one tolerance (issue 12)."""
        if goal is None:
            return self.controller
        base = self.default
        if goal.planner is not None:
            if goal.planner not in self.choices:
                raise PlannerError(f"planner {goal.planner.value!r} is not loaded in this service")
            base = self.choices[goal.planner]
        return base.with_goal_tol(goal.goal_tol_m)

    def _brake(self) -> None:
        self.v, self.w = brake_step(SCALAR, self.v, self.w, self.p)

    def step(
        self, x_m: float, y_m: float, theta_rad: float, valid: bool = True, hold: bool = False
    ) -> PlannerOutput:
        goal = self.goal
        if goal is None or not valid:
            self._brake()
            return PlannerOutput(0.0, 0.0, False)
        d, e = goal_features(SCALAR, x_m, y_m, theta_rad, goal.x_m, goal.y_m)
        if not self.reached and is_reached(d, goal.goal_tol_m):
            self.reached = True
        if self.reached and goal.heading_rad is not None and (self.v == 0.0 or hold):
            return self._park(goal, d, e, theta_rad, hold)
        if self.reached:
            if self.controller.governed_brake:
                self.v, self.w = goal_brake_step(SCALAR, self.v, self.w, d, e, self.p)
            else:
                self._brake()
            at_rest = self.v == 0.0 and self.w == 0.0
            if at_rest and goal.heading_rad is not None:
                return self._park(goal, d, e, theta_rad, hold)
            event = at_rest and not self.at_rest_reported
            if event:
                self.at_rest_reported = True
            return PlannerOutput(
                self.v, self.w, True, d, e, goal_reached=at_rest, rest_event=event, final_error_m=d
            )
        if hold:
            self._brake()
            return PlannerOutput(self.v, self.w, True, d, e)
        dec = self.controller.decide_one(d, e, self.v, self.w)
        v1 = speed_next(SCALAR, self.v, dec.a_v, self.p)
        w1 = omega_next(SCALAR, self.w, dec.a_w, self.p, dec.omega_zero)
        self.v, self.w = v1, w1
        return PlannerOutput(
            v1,
            w1,
            True,
            d,
            e,
            state_index=dec.state,
            action_raw=dec.action_raw,
            action_exec=dec.action_exec,
            hysteresis_active=dec.hysteresis_active,
            zero_lock_active=dec.zero_lock_active,
        )

    def _park(self, goal: Goal, d: float, e: float, theta_rad: float, hold: bool) -> PlannerOutput:
        """At the goal, v = 0: turn in place to the goal's heading, then rest (reached)."""
        assert goal.heading_rad is not None
        error = wrap_pi(goal.heading_rad - theta_rad)
        if hold:
            self._brake()  # the supervisor brakes: omega down within the limit, no turn
        elif not self.parked:
            self.w = park_turn_step(self.w, error, goal.heading_tol_rad, self.p)
            self.parked = self.w == 0.0 and abs(error) <= goal.heading_tol_rad
        at_rest = self.parked and self.v == 0.0 and self.w == 0.0
        event = at_rest and not self.at_rest_reported
        if event:
            self.at_rest_reported = True
        return PlannerOutput(
            self.v, self.w, True, d, e, goal_reached=at_rest, rest_event=event, final_error_m=d
        )
