"""The planner's state and action spaces (paper section 2): the goal features d_t and e_t (eq. 2), their
binning into one integer state (eq. 3) and the acceleration grid (eq. 4).

Each function takes the backend first (:mod:`services.planner.ops`): SCALAR for one state, VECTOR for arrays
of environments.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import numpy.typing as npt

from services.planner.errors import PlannerError
from services.planner.ops import Levels, Ops
from shared.params import PlannerParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


# --- features (eq. 2) -------------------------------------------------------------------------------


def goal_features(ops: Ops, x: Any, y: Any, theta: Any, gx: Any, gy: Any) -> tuple[Any, Any]:
    """d_t = ||g - p|| and e_t = wrap_pi(atan2(y_g - y, x_g - x) - theta) (eq. 2)."""
    dx = gx - x
    dy = gy - y
    return ops.hypot(dx, dy), ops.wrap(ops.arctan2(dy, dx) - theta)


# --- binning (eq. 3) ------------------------------------------------------------------------------


def uniform_edges(lo: float, hi: float, n: int) -> FloatArray:
    """The n - 1 interior edges of n equal bins over [lo, hi]."""
    return np.asarray(lo + (hi - lo) * np.arange(1, n) / n, dtype=np.float64)


def mirrored_edges(positive: tuple[float, ...], n: int, outer: float, what: str) -> FloatArray:
    """Interior edges of n bins symmetric about 0 from the interior edges of the positive half.

    With n even, 0 is an edge (the bins tell the sign) and ``positive`` holds n/2 - 1 edges; with n odd, the
    centre bin straddles 0 and ``positive`` holds (n - 1)/2 edges.
    """
    pos = np.asarray(positive, dtype=np.float64)
    need = n // 2 - 1 if n % 2 == 0 else (n - 1) // 2
    if len(pos) != need:
        raise PlannerError(f"{what}: {n} bins need {need} positive edges, got {len(pos)}")
    if len(pos) and (pos[0] <= 0.0 or pos[-1] >= outer or np.any(np.diff(pos) <= 0)):
        raise PlannerError(
            f"{what}: positive edges must increase strictly inside (0, {outer}), got {positive}"
        )
    middle = [0.0] if n % 2 == 0 else []
    return np.concatenate([-pos[::-1], middle, pos])


def distance_edges(p: PlannerParams) -> FloatArray:
    """Distance bins: ``d_fine_res_m`` wide up to ``d_fine_m``, then the table's 1.0 m grid up to ``d_max_m``.

    Distances beyond ``d_max_m`` fall in the last bin. The bin below goalTol is never a decision state.
    """
    fine = np.arange(1, round(p.d_fine_m / p.d_fine_res_m) + 1) * p.d_fine_res_m
    coarse = p.d_fine_m + np.arange(1, round((p.d_max_m - p.d_fine_m) / p.grid_res_m) + 1) * p.grid_res_m
    return np.round(np.concatenate([fine, coarse]), 9)


@dataclass(frozen=True, eq=False)
class Bins:
    """Interior bin edges of (d, e, v, omega); a value equal to an edge falls in the upper bin."""

    d_edges: FloatArray
    e_edges: FloatArray
    v_edges: FloatArray
    w_edges: FloatArray

    def __post_init__(self) -> None:
        for name in ("d_edges", "e_edges", "v_edges", "w_edges"):
            edges = getattr(self, name)
            if edges.ndim != 1 or np.any(np.diff(edges) <= 0):
                raise PlannerError(f"{name} must be strictly increasing, got {edges}")

    @cached_property
    def shape(self) -> tuple[int, int, int, int]:
        return (len(self.d_edges) + 1, len(self.e_edges) + 1, len(self.v_edges) + 1, len(self.w_edges) + 1)

    @property
    def n_states(self) -> int:
        n_d, n_e, n_v, n_w = self.shape
        return n_d * n_e * n_v * n_w

    @cached_property
    def _levels(self) -> tuple[Levels, Levels, Levels, Levels]:
        return (
            Levels.of(self.d_edges),
            Levels.of(self.e_edges),
            Levels.of(self.v_edges),
            Levels.of(self.w_edges),
        )

    def indices(self, ops: Ops, d: Any, e: Any, v: Any, w: Any) -> tuple[Any, Any, Any, Any]:
        """The 4-D bin index (i_d, i_e, i_v, i_omega)."""
        ld, le, lv, lw = self._levels
        return (
            ops.searchsorted(ld, d),
            ops.searchsorted(le, e),
            ops.searchsorted(lv, v),
            ops.searchsorted(lw, w),
        )

    def index(self, ops: Ops, d: Any, e: Any, v: Any, w: Any) -> Any:
        """The flattened state s_t = ((i_d * N_e + i_e) * N_v + i_v) * N_omega + i_omega."""
        ld, le, lv, lw = self._levels
        i_d, i_e, i_v, i_w = (
            ops.searchsorted(ld, d),
            ops.searchsorted(le, e),
            ops.searchsorted(lv, v),
            ops.searchsorted(lw, w),
        )
        _, n_e, n_v, n_w = self.shape
        return ops.as_index(((i_d * n_e + i_e) * n_v + i_v) * n_w + i_w)

    def unflatten(self, s: Any) -> tuple[IntArray, IntArray, IntArray, IntArray]:
        i = np.unravel_index(np.asarray(s), self.shape)
        return (i[0], i[1], i[2], i[3])

    def as_dict(self) -> dict[str, list[float]]:
        return {k: [float(x) for x in getattr(self, k)] for k in ("d_edges", "e_edges", "v_edges", "w_edges")}


def make_bins(p: PlannerParams) -> Bins:
    """The bins of a profile: explicit edges where the profile gives them, else uniform over the range."""
    if p.e_edges_rad:
        e_edges = mirrored_edges(p.e_edges_rad, p.n_theta, math.pi, "e_edges_rad")
    else:
        e_edges = uniform_edges(-math.pi, math.pi, p.n_theta)
    if p.omega_edges_radps:
        if not math.isclose(-p.omega_min_radps, p.omega_max_radps):
            raise PlannerError("omega_edges_radps needs symmetric angular-speed limits")
        w_edges = mirrored_edges(p.omega_edges_radps, p.n_omega, p.omega_max_radps, "omega_edges_radps")
    else:
        w_edges = uniform_edges(p.omega_min_radps, p.omega_max_radps, p.n_omega)
    if p.v_edges_mps:
        v_edges = np.asarray(p.v_edges_mps, dtype=np.float64)
        if len(v_edges) != p.n_v - 1:
            raise PlannerError(f"v_edges_mps: {p.n_v} bins need {p.n_v - 1} edges, got {len(v_edges)}")
    else:
        v_edges = uniform_edges(p.v_min_mps, p.v_max_mps, p.n_v)
    return Bins(distance_edges(p), e_edges, v_edges, w_edges)


# --- action grid (eq. 4) --------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def grid_levels(lo: float, hi: float, step: float) -> Levels:
    """The levels lo, lo + step, ..., hi of one acceleration axis.

    Cached: the governors ask for the same two grids several times per decision, and the planner service
    decides one state at a time. Read-only, since every caller shares the one object.
    """
    n = round((hi - lo) / step)
    if n < 1 or not math.isclose(lo + n * step, hi, rel_tol=1e-9, abs_tol=1e-12):
        raise PlannerError(f"acceleration grid step {step} does not divide [{lo}, {hi}]")
    return Levels.of(np.round(lo + step * np.arange(n + 1), 12))


# The grids of the parameter objects in use, by identity (PlannerParams is frozen): a dictionary hit is a
# third of grid_levels' cost, and the governors ask several times per decision.
_GRIDS: dict[int, tuple[PlannerParams, Levels, Levels]] = {}


def _grids(p: PlannerParams) -> tuple[PlannerParams, Levels, Levels]:
    if len(_GRIDS) > 256:
        _GRIDS.clear()
    hit = _GRIDS[id(p)] = (
        p,
        grid_levels(p.a_v_min_mps2, p.a_v_max_mps2, p.da_v_mps2),
        grid_levels(p.a_omega_min_radps2, p.a_omega_max_radps2, p.da_omega_radps2),
    )
    return hit


def a_v_levels(p: PlannerParams) -> Levels:
    """The linear-acceleration levels {a_v} of table 3, ascending."""
    hit = _GRIDS.get(id(p))
    return (hit if hit is not None and hit[0] is p else _grids(p))[1]


def a_w_levels(p: PlannerParams) -> Levels:
    """The angular-acceleration levels {a_omega} of table 3, ascending."""
    hit = _GRIDS.get(id(p))
    return (hit if hit is not None and hit[0] is p else _grids(p))[2]


@dataclass(frozen=True, eq=False)
class ActionGrid:
    """The Cartesian product {a_v} x {a_omega}; action index = i_v * N_a_omega + i_omega."""

    a_v_levels: Levels
    a_w_levels: Levels

    @property
    def a_v(self) -> FloatArray:
        return self.a_v_levels.array

    @property
    def a_w(self) -> FloatArray:
        return self.a_w_levels.array

    @property
    def n(self) -> int:
        return self.a_v_levels.n * self.a_w_levels.n

    def accelerations(self, ops: Ops, action: Any) -> tuple[Any, Any]:
        i_v, i_w = ops.divmod(action, self.a_w_levels.n)
        return ops.take(self.a_v_levels, i_v), ops.take(self.a_w_levels, i_w)

    def nearest(self, ops: Ops, a_v: Any, a_w: Any) -> Any:
        """The grid action closest to (a_v, a_omega), per axis (used to report an executed action)."""
        i_v = ops.nearest_level(self.a_v_levels, a_v)
        i_w = ops.nearest_level(self.a_w_levels, a_w)
        return ops.as_index(i_v * self.a_w_levels.n + i_w)


def make_actions(p: PlannerParams) -> ActionGrid:
    return ActionGrid(a_v_levels(p), a_w_levels(p))
