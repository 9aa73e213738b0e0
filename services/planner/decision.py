"""One decision of the planner: the greedy choice among the admissible actions (paper section 2, "a purely
greedy policy is used at evaluation") and the policy-side logic applied to an action, for one state
(SCALAR) or for arrays of environments (VECTOR), written once.

:func:`apply_policy_side` applies the mechanisms in this order, each taking the previous one's output:
hysteresis (paper), the turn governor (ours), the stopping governor (ours), zero-lock (paper), and the
stopping governor's drive-off (ours). Training, evaluation and the service all go through it.
:func:`decide` is the frozen greedy policy: bin the features (eq. 3), argmax_a Q(s, a) over the admissible
actions (ties: the lowest index, so that a frozen table is deterministic), then :func:`apply_policy_side`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from services.planner.errors import PlannerError
from services.planner.features import ActionGrid, Bins
from services.planner.governors import (
    Admissible,
    admissible,
    drive_off,
    goal_line,
    stop_governor,
    turn_governor,
)
from services.planner.kinematics import executed_a_omega, omega_next
from services.planner.ops import Ops
from services.planner.policy_side import PolicySide, ZeroLock, hysteresis, zero_lock
from shared.params import PlannerParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


class SideResult(NamedTuple):
    """What the policy-side logic made of an action (floats, or arrays over environments)."""

    a_v: Any  # the linear acceleration passed to eq. 5
    a_w: Any  # the angular acceleration passed to eq. 5
    omega_zero: Any  # eq. 5 clamps omega_{t+1} = 0 here
    hysteresis_active: Any  # hysteresis changed the raw action
    zero_lock_active: Any  # zero-lock changed the transition
    stop_governor_active: Any  # the stopping governor lowered (or raised, to drive off) a_v
    turn_governor_active: Any  # the turn governor changed a_omega


def apply_policy_side(
    ops: Ops,
    a_w: Any,
    d: Any,
    e: Any,
    w: Any,
    p: PlannerParams,
    side: PolicySide,
    *,
    a_v: Any = None,
    v: Any = None,
    adm: Admissible | None = None,
) -> SideResult:
    """Hysteresis, the turn governor, then zero-lock on a_omega; the stopping governor on a_v (``a_v`` and
    ``v`` are needed for it).

    A mechanism is *active* on a step when its condition holds and it changed what the raw greedy action
    would have done (what tables 9 and 10 count); a later mechanism takes the earlier one's output as its
    input. ``adm``: :func:`~services.planner.governors.admissible` of the same (d, e, v, w), when the
    caller has computed it already (the governors then reuse its rows instead of computing them again).
    """
    none = ops.false_like(a_w)
    a_v_out = ops.zeros_like(a_w) if a_v is None else a_v
    hyst_active = none
    if side.hysteresis:
        a_w, hyst_active = hysteresis(ops, a_w, e, w, p)
    line: Any = None  # the heading line the governors read (GoalLine)
    ok_v = ok_w = None
    if side.governed:
        if a_v is None or v is None:
            raise PlannerError("the governors need a_v and v")
        line = goal_line(ops, d, e, p) if adm is None else adm.line
        if adm is not None:
            ok_v, ok_w = adm.a_v_ok, adm.a_w_ok
    turn_active = stop_active = none
    if side.turn_governor:
        a_w, turn_active = turn_governor(ops, a_w, line, w, p, ok_w)
    if side.stop_governor:
        a_v_out, stop_active = stop_governor(ops, a_v_out, line, v, p, ok_v)
    omega_zero = lock_active = none
    if side.zero_lock is not ZeroLock.OFF:
        a_w, omega_zero, lock_active = zero_lock(ops, side.zero_lock, a_w, d, e, w, p)
    if side.stop_governor:
        a_v_out, started = drive_off(ops, a_v_out, a_w, omega_zero, line, v, w, p, ok_v)
        stop_active = stop_active | started
    return SideResult(a_v_out, a_w, omega_zero, hyst_active, lock_active, stop_active, turn_active)


# --- the greedy decision ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Decision:
    """What a controller chose for a batch of states (arrays over environments)."""

    a_v: FloatArray  # linear acceleration passed to equation 5, m/s^2
    a_w: FloatArray  # angular acceleration passed to equation 5, rad/s^2
    omega_zero: BoolArray  # zero-lock clamp omega_{t+1} = 0
    state: IntArray  # flattened Q-table state (-1 for controllers without one)
    action_raw: IntArray  # greedy action of the table, before any policy-side logic (-1 without one)
    action_exec: IntArray  # grid action closest to what is executed (-1 without one)
    hysteresis_active: BoolArray
    zero_lock_active: BoolArray
    stop_governor_active: BoolArray
    turn_governor_active: BoolArray


class OneDecision(NamedTuple):
    """What a controller chose for one state (the fields of :class:`Decision`, as Python scalars)."""

    a_v: float
    a_w: float
    omega_zero: bool
    state: int
    action_raw: int
    action_exec: int
    hysteresis_active: bool
    zero_lock_active: bool
    stop_governor_active: bool
    turn_governor_active: bool


def decide(
    ops: Ops,
    q: Any,
    bins: Bins,
    actions: ActionGrid,
    p: PlannerParams,
    side: PolicySide,
    d: Any,
    e: Any,
    v: Any,
    w: Any,
) -> tuple[Any, ...]:
    """The greedy decision for (d, e, v, omega): the fields of :class:`Decision`, in its order."""
    s = bins.index(ops, d, e, v, w)
    rows = ops.q_rows(q, s)
    raw = ops.argmax_level(rows)
    adm = admissible(ops, d, e, v, w, p, side)
    if adm is None:
        chosen = raw
        stop_active = turn_active = ops.false_like(raw)
    else:
        # The governors restrict the choice: the best admissible action (the raw one if admissible).
        chosen = ops.masked_argmax(rows, adm.mask)
        changed = ops.not_(ops.pick(adm.mask, raw))
        turn_active = changed & ops.not_(ops.pick(adm.a_w_ok, raw % actions.a_w_levels.n))
        stop_active = changed & ops.not_(turn_active)
    a_v_raw, a_w_raw = actions.accelerations(ops, chosen)
    res = apply_policy_side(ops, a_w_raw, d, e, w, p, side, a_v=a_v_raw, v=v, adm=adm)
    w_exec = executed_a_omega(
        ops, w, omega_next(ops, w, res.a_w, p, res.omega_zero), res.a_w, res.omega_zero, p
    )
    w_exec = ops.clip(w_exec, p.a_omega_min_radps2, p.a_omega_max_radps2)
    # The grid action nearest to what is executed; the chosen one where nothing changed it.
    unchanged = (res.a_v == a_v_raw) & (w_exec == a_w_raw)
    exec_action = ops.where_lazy(unchanged, chosen, actions.nearest, ops, res.a_v, w_exec)
    return (
        res.a_v,
        res.a_w,
        res.omega_zero,
        s,
        raw,
        exec_action,
        res.hysteresis_active,
        res.zero_lock_active,
        stop_active | res.stop_governor_active,
        turn_active | res.turn_governor_active,
    )
