"""Planner episodes (paper section 2): one transition of the MDP, how an episode ends, its starts, and the
environments in the Gymnasium shape.

=============  ==========================================================================  =============
state          binned (d, e, v, omega), flattened to one integer (``Bins.index``, eq. 3)    m, rad, m/s,
                                                                                              rad/s
action         index into the 3 x 3 grid {a_v} x {a_omega} of table 3 (eq. 4)               m/s^2, rad/s^2
transition     the policy-side logic, then equation 5 (:func:`transition`)
episode end    reached (d_{t+1} <= goalTol), failure (left the [-b, b]^2 workspace), timeout
               (:func:`termination`); all three terminal
reward         R_task + R_shape (eq. 7-11, :mod:`services.planner.reward`)
=============  ==========================================================================  =============

:func:`transition` is the one step of the decision process: the vectorized trainer (:class:`BatchEnv`),
the plain per-step trainer (one state, SCALAR) and :class:`PlannerEnv` all run it. After the goal the
robot comes to rest: the evaluation and the service brake the reference (:func:`brake_move`), and the final
position is where it rests (:func:`~services.planner.kinematics.rest_pose` unrolls the same braking).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from services.planner.decision import SideResult, apply_policy_side
from services.planner.errors import PlannerError
from services.planner.features import ActionGrid, Bins, goal_features, make_actions, make_bins
from services.planner.governors import Admissible, goal_brake_step
from services.planner.kinematics import brake_step, executed_a_omega, kinematics, pose_next, rest_pose
from services.planner.ops import VECTOR, Ops
from services.planner.policy_side import PolicySide, ZeroLock, profile_side
from services.planner.reward import ALL_TERMS, StepQuantities, reward_terms, total_reward
from shared.params import Params, PlannerParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

# Episode outcomes, as small integers so that arrays of them stay cheap.
RUNNING, REACHED, FAILED, TIMEOUT = 0, 1, 2, 3
OUTCOME_NAMES = {RUNNING: "running", REACHED: "reached", FAILED: "workspace", TIMEOUT: "timeout"}


# --- how an episode ends ----------------------------------------------------------------------------


def timeout_steps(p: PlannerParams) -> int:
    """The episode's step limit, ``episode_timeout_s`` / dt."""
    return round(p.episode_timeout_s / p.dt_s)


def is_reached(d: Any, goal_tol_m: float) -> Any:
    """The goal is reached on the step where d_{t+1} <= goalTol."""
    return d <= goal_tol_m


def left_workspace(ops: Ops, x: Any, y: Any, p: PlannerParams) -> Any:
    """(x, y) outside the rectangular workspace [-b, b]^2."""
    bound = p.workspace_bound_m
    return (ops.abs(x) > bound) | (ops.abs(y) > bound)


def termination(ops: Ops, d_next: Any, outside: Any, steps: Any, p: PlannerParams) -> tuple[Any, Any, Any]:
    """(reached, failed, timed_out) after ``steps`` decision steps; at most one holds.

    Reached wins over leaving the workspace on the same step, and both over the timeout.
    """
    reached = is_reached(d_next, p.goal_tol_m)
    failed = ops.not_(reached) & outside
    timed_out = ops.not_(reached) & ops.not_(failed) & (steps >= timeout_steps(p))
    return reached, failed, timed_out


def outcome_code(ops: Ops, reached: Any, failed: Any, timed_out: Any) -> Any:
    """RUNNING, REACHED, FAILED or TIMEOUT (int8 in VECTOR)."""
    return ops.select((reached, failed, timed_out), (REACHED, FAILED, TIMEOUT), RUNNING)


# --- one transition -------------------------------------------------------------------------------


@dataclass(eq=False)
class EpisodeState:
    """The continuous state of one episode (floats) or of many (arrays): pose, speeds, goal, features,
    s_0 = sign(e_0) of r_sign, and the steps taken."""

    x: Any
    y: Any
    theta: Any
    v: Any
    w: Any
    gx: Any
    gy: Any
    d: Any = 0.0
    e: Any = 0.0
    s0: Any = 0.0
    t: Any = 0

    @classmethod
    def start(cls, ops: Ops, x: Any, y: Any, theta: Any, v: Any, w: Any, gx: Any, gy: Any) -> EpisodeState:
        d, e = goal_features(ops, x, y, theta, gx, gy)
        return cls(x, y, theta, v, w, gx, gy, d, e, ops.sign(e), ops.as_index(ops.zeros_like(x)))


class Transition(NamedTuple):
    """The next continuous state and what the step gave."""

    x: Any
    y: Any
    theta: Any
    v: Any
    w: Any
    d: Any
    e: Any
    t: Any
    reward: Any
    outcome: Any
    terms: dict[str, Any]
    a_w_exec: Any  # the angular acceleration equation 5 executed
    side: SideResult


def transition(
    ops: Ops,
    st: Any,
    a_v: Any,
    a_w: Any,
    params: Params,
    side: PolicySide,
    terms: frozenset[str],
    adm: Admissible | None = None,
) -> Transition:
    """One step of the MDP from ``st`` (an :class:`EpisodeState` or a :class:`BatchEnv`) under the raw
    accelerations (a_v, a_omega): the policy-side logic, equation 5, the features (eq. 2), how the episode
    ends, and the reward of the enabled ``terms``. ``adm``: the governors' admissible sets of ``st``, when
    the caller has them (they are not computed again)."""
    p = params.planner
    res = apply_policy_side(ops, a_w, st.d, st.e, st.w, p, side, a_v=a_v, v=st.v, adm=adm)
    x1, y1, th1, v1, w1 = kinematics(
        ops, st.x, st.y, st.theta, st.v, st.w, res.a_v, res.a_w, p, res.omega_zero
    )
    d1, e1 = goal_features(ops, x1, y1, th1, st.gx, st.gy)
    t1 = st.t + 1
    reached, failed, timed_out = termination(ops, d1, left_workspace(ops, x1, y1, p), t1, p)
    d_rest = d1
    if params.reward.k_rest != 0.0 and "rest" in terms and ops.any(reached):
        # r_rest: the distance from the goal where the robot comes to rest (arrays: the reached ones)
        x_r, y_r, th_r, v_r, w_r, gx_r, gy_r = ops.subset(reached, x1, y1, th1, v1, w1, st.gx, st.gy)
        rx, ry, _ = rest_pose(x_r, y_r, th_r, v_r, w_r, p)
        d_rest = ops.scatter(reached, np.hypot(gx_r - rx, gy_r - ry))
    a_w_exec = executed_a_omega(ops, st.w, w1, res.a_w, res.omega_zero, p)
    q = StepQuantities(st.d, st.e, st.w, d1, e1, v1, w1, res.a_v, a_w_exec, st.s0, timed_out, reached, d_rest)
    values = reward_terms(ops, q, params.reward, p, terms)
    reward = total_reward(ops, values, d1)
    outcome = outcome_code(ops, reached, failed, timed_out)
    return Transition(x1, y1, th1, v1, w1, d1, e1, t1, reward, outcome, values, a_w_exec, res)


def brake_move(
    ops: Ops,
    x: Any,
    y: Any,
    theta: Any,
    v: Any,
    w: Any,
    p: PlannerParams,
    goal: tuple[Any, Any] | None = None,
) -> tuple[Any, Any, Any, Any, Any]:
    """One braking step after the goal: :func:`~services.planner.kinematics.brake_step` (toward ``goal``,
    :func:`~services.planner.governors.goal_brake_step`), then the pose update of equation 5."""
    if goal is None:
        v1, w1 = brake_step(ops, v, w, p)
    else:
        d, e = goal_features(ops, x, y, theta, goal[0], goal[1])
        v1, w1 = goal_brake_step(ops, v, w, d, e, p)
    x1, y1, th1 = pose_next(ops, x, y, theta, v1, w1, p)
    return x1, y1, th1, v1, w1


# --- starts -----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Starts:
    """Initial conditions and goals of a batch of episodes."""

    x: FloatArray
    y: FloatArray
    theta: FloatArray
    v: FloatArray
    w: FloatArray
    gx: FloatArray
    gy: FloatArray

    def __len__(self) -> int:
        return len(self.x)

    def take(self, idx: Any) -> Starts:
        return Starts(*(getattr(self, f)[idx] for f in ("x", "y", "theta", "v", "w", "gx", "gy")))


def sample_starts(
    rng: np.random.Generator,
    n: int,
    p: PlannerParams,
    *,
    d_min_m: float,
    d_max_m: float,
    rest_fraction: float,
    log_uniform: bool = False,
) -> Starts:
    """Random start poses and goals: the start uniform in the central square, the goal at a random bearing.

    The central square is the workspace shrunk by ``d_max_m`` plus ``goal_margin_m``, so that every goal lies
    at least that margin inside it (a robot braking to rest at the goal stays in the workspace). A fraction
    ``rest_fraction`` of the episodes starts at rest; the others start with (v, omega) drawn uniformly from
    the lattice that the acceleration grid reaches from rest (multiples of da_v dt and da_omega dt), so
    that, as in operation, omega returns to exactly zero when the agent cancels its turn.
    """
    half = p.workspace_bound_m - d_max_m - p.goal_margin_m
    if half < 0:
        raise PlannerError(
            f"goal distance {d_max_m} m does not fit the workspace bound {p.workspace_bound_m} m"
        )
    x = rng.uniform(-half, half, n)
    y = rng.uniform(-half, half, n)
    theta = rng.uniform(-math.pi, math.pi, n)
    if log_uniform:
        d0 = np.exp(rng.uniform(math.log(d_min_m), math.log(d_max_m), n))
    else:
        d0 = rng.uniform(d_min_m, d_max_m, n)
    bearing = rng.uniform(-math.pi, math.pi, n)
    dv = p.da_v_mps2 * p.dt_s
    dw = p.da_omega_radps2 * p.dt_s
    k_v = rng.integers(math.ceil(p.v_min_mps / dv - 1e-9), math.floor(p.v_max_mps / dv + 1e-9) + 1, n)
    k_w = rng.integers(
        math.ceil(p.omega_min_radps / dw - 1e-9), math.floor(p.omega_max_radps / dw + 1e-9) + 1, n
    )
    v: FloatArray = np.asarray(dv * k_v, dtype=np.float64)
    w: FloatArray = np.asarray(dw * k_w, dtype=np.float64)
    rest = rng.random(n) < rest_fraction
    v[rest] = 0.0
    w[rest] = 0.0
    return Starts(x, y, theta, v, w, x + d0 * np.cos(bearing), y + d0 * np.sin(bearing))


def training_starts(rng: np.random.Generator, n: int, p: PlannerParams) -> Starts:
    """The training distribution (decision): log-uniform goal distance, a share of starts at rest."""
    return sample_starts(
        rng,
        n,
        p,
        d_min_m=p.start_min_dist_m,
        d_max_m=p.train_d_max_m,
        rest_fraction=p.train_rest_fraction,
        log_uniform=True,
    )


# --- environments -------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StepOutcome:
    state: IntArray
    reward: FloatArray
    outcome: npt.NDArray[np.int8]
    a_w_exec: FloatArray
    hysteresis_active: BoolArray
    zero_lock_active: BoolArray
    stop_governor_active: BoolArray
    turn_governor_active: BoolArray
    terms: dict[str, FloatArray]


_FIELDS = ("x", "y", "theta", "v", "w", "gx", "gy", "d", "e", "s0", "t")


@dataclass(eq=False)
class BatchEnv:
    """Many planner episodes at once, stepped together (the Gymnasium shape, vectorized).

    ``step`` runs :func:`transition` for every environment and returns the next state, the reward and the
    outcome; finished environments keep their terminal state until :meth:`reset` replaces them.
    """

    params: Params
    side: PolicySide
    terms: frozenset[str] = frozenset(ALL_TERMS)
    bins: Bins = field(init=False)
    actions: ActionGrid = field(init=False)
    # the EpisodeState of every environment, one array per field
    x: FloatArray = field(init=False, repr=False)
    y: FloatArray = field(init=False, repr=False)
    theta: FloatArray = field(init=False, repr=False)
    v: FloatArray = field(init=False, repr=False)
    w: FloatArray = field(init=False, repr=False)
    gx: FloatArray = field(init=False, repr=False)
    gy: FloatArray = field(init=False, repr=False)
    d: FloatArray = field(init=False, repr=False)
    e: FloatArray = field(init=False, repr=False)
    s0: FloatArray = field(init=False, repr=False)
    t: IntArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.bins = make_bins(self.params.planner)
        self.actions = make_actions(self.params.planner)
        self.timeout_steps = timeout_steps(self.params.planner)
        self._set(EpisodeState.start(VECTOR, *(np.zeros(0) for _ in range(7))))

    def __len__(self) -> int:
        return len(self.x)

    def _set(self, st: EpisodeState) -> None:
        for name in _FIELDS:
            setattr(self, name, getattr(st, name))

    def reset(self, starts: Starts, idx: Any = None) -> IntArray:
        """Start new episodes (all, or at ``idx``); return the states of the reset environments."""
        fresh = EpisodeState.start(VECTOR, *(getattr(starts, f).copy() for f in _FIELDS[:7]))
        if idx is None:
            self._set(fresh)
            return self.state()
        for name in _FIELDS:
            getattr(self, name)[idx] = getattr(fresh, name)
        return self.bins.index(VECTOR, fresh.d, fresh.e, fresh.v, fresh.w)

    def keep(self, mask: BoolArray) -> None:
        """Drop the environments where ``mask`` is false."""
        for name in _FIELDS:
            setattr(self, name, getattr(self, name)[mask])

    def state(self) -> IntArray:
        return self.bins.index(VECTOR, self.d, self.e, self.v, self.w)

    def step(self, action: IntArray, adm: Admissible | None = None) -> StepOutcome:
        """Step every environment; ``adm``: :func:`~services.planner.governors.admissible` of the current
        states, if the caller has it."""
        a_v, a_w = self.actions.accelerations(VECTOR, action)
        tr = transition(VECTOR, self, a_v, a_w, self.params, self.side, self.terms, adm)
        self.x, self.y, self.theta, self.v, self.w = tr.x, tr.y, tr.theta, tr.v, tr.w
        self.d, self.e, self.t = tr.d, tr.e, tr.t
        return StepOutcome(
            state=self.state(),
            reward=tr.reward,
            outcome=tr.outcome,
            a_w_exec=tr.a_w_exec,
            hysteresis_active=tr.side.hysteresis_active,
            zero_lock_active=tr.side.zero_lock_active,
            stop_governor_active=tr.side.stop_governor_active,
            turn_governor_active=tr.side.turn_governor_active,
            terms=tr.terms,
        )


class PlannerEnv:
    """One planner episode in the Gymnasium shape: ``reset(seed=...)`` and ``step(action)``.

    The observation is the flattened discrete state; ``info`` carries the continuous features.
    Episode ends: ``terminated`` when the goal is reached or the workspace is left, ``truncated`` never (the
    paper treats the timeout as a terminal event with its own penalty, so it is ``terminated`` too).
    """

    def __init__(
        self, params: Params, side: PolicySide | None = None, terms: frozenset[str] | None = None
    ) -> None:
        self.params = params
        self._env = BatchEnv(
            params,
            profile_side(params.planner, zero_lock=ZeroLock.BRAKE) if side is None else side,
            frozenset(ALL_TERMS) if terms is None else terms,
        )
        self.np_random = np.random.default_rng()

    @property
    def bins(self) -> Bins:
        return self._env.bins

    @property
    def actions(self) -> ActionGrid:
        return self._env.actions

    def reset(self, *, seed: int | None = None, starts: Starts | None = None) -> tuple[int, dict[str, Any]]:
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        if starts is None:
            starts = training_starts(self.np_random, 1, self.params.planner)
        s = self._env.reset(starts)
        return int(s[0]), self._info()

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        out = self._env.step(np.array([action], dtype=np.int64))
        info = self._info()
        info["outcome"] = OUTCOME_NAMES[int(out.outcome[0])]
        info["terms"] = {k: float(v[0]) for k, v in out.terms.items()}
        return int(out.state[0]), float(out.reward[0]), bool(out.outcome[0] != RUNNING), False, info

    def _info(self) -> dict[str, Any]:
        e = self._env
        return {
            "x_m": float(e.x[0]),
            "y_m": float(e.y[0]),
            "theta_rad": float(e.theta[0]),
            "v_mps": float(e.v[0]),
            "omega_radps": float(e.w[0]),
            "d_m": float(e.d[0]),
            "e_rad": float(e.e[0]),
        }
