"""A classical goal-reaching controller under the planner's limits: the comparison baseline of the evaluation.

Move-to-pose / pure-pursuit style (PythonRobotics' ``move_to_pose`` with the final-heading term dropped, since
the task has no goal heading): steer the heading error e to zero with a rate that can still stop at e = 0
under the angular-acceleration limit, drive forward only when roughly facing the goal, with a speed that can
still stop at the goal under the deceleration limit, and slow down in proportion to cos(e). The desired
(v, omega) are reached through accelerations clipped to table 3's limits, so the baseline obeys exactly the
same speed and acceleration bounds as the Q-learning planner and runs through the same equation 5 and the
same "reached, then brake to rest" logic in :func:`evaluate.rollout`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.planner.decision import Decision
from shared.params import PlannerParams


@dataclass(frozen=True)
class MoveToPoseGains:
    k_e: float = 1.0  # 1/s: omega_d = k_e * e (before the stopping and speed bounds)
    k_rho: float = 4.0  # 1/s: v_d = k_rho * d (before the stopping and speed bounds)
    drive_heading_rad: float = math.radians(30.0)  # drive only when |e| is below this
    stop_margin: float = 0.9  # plan with this share of the deceleration limits, to leave room for dt


class MoveToPose:
    """Continuous accelerations toward a move-to-pose (v_d, omega_d), within the limits of table 3."""

    def __init__(self, params: PlannerParams, gains: MoveToPoseGains | None = None) -> None:
        self.p = params
        self.gains = gains or MoveToPoseGains()

    def decide(self, d: Any, e: Any, v: Any, w: Any) -> Decision:
        p, g = self.p, self.gains
        d = np.asarray(d, dtype=np.float64)
        e = np.asarray(e, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        w = np.asarray(w, dtype=np.float64)
        abs_e = np.abs(e)
        # omega that can still be braked to zero before e = 0: omega^2 / (2 a) <= |e|
        w_stop = np.sqrt(2.0 * g.stop_margin * p.a_omega_max_radps2 * abs_e)
        w_d = np.sign(e) * np.minimum.reduce([np.full_like(e, p.omega_max_radps), g.k_e * abs_e, w_stop])
        # v that can still be braked to zero at the goal, reduced when not facing it
        v_stop = np.sqrt(2.0 * g.stop_margin * -p.a_v_min_mps2 * d)
        facing = np.where(abs_e < g.drive_heading_rad, np.cos(e), 0.0)
        v_d = np.clip(
            np.minimum.reduce([np.full_like(d, p.v_max_mps), g.k_rho * d, v_stop]) * facing, 0.0, None
        )
        a_v = np.clip((v_d - v) / p.dt_s, p.a_v_min_mps2, p.a_v_max_mps2)
        a_w = np.clip((w_d - w) / p.dt_s, p.a_omega_min_radps2, p.a_omega_max_radps2)
        n = len(d)
        none = np.full(n, -1, dtype=np.int64)
        false = np.zeros(n, dtype=bool)
        return Decision(a_v, a_w, false, none, none, none, false, false.copy(), false.copy(), false.copy())
