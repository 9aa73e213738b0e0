"""The planner's kinematic surrogate (paper section 2, eq. 5) and the braking it implies.

Equation 5 saturates the velocities first and then moves the pose with the new ones (semi-implicit):

    v_{t+1}      = sat(v_t + a_v dt, v_min, v_max)          (:func:`speed_next`)
    omega_{t+1}  = sat(omega_t + a_omega dt, omega_min, omega_max)   (:func:`omega_next`)
    x_{t+1}      = x_t + v_{t+1} cos(theta_t) dt             (:func:`pose_next`)
    y_{t+1}      = y_t + v_{t+1} sin(theta_t) dt
    theta_{t+1}  = wrap_pi(theta_t + omega_{t+1} dt)

The "reached, then brake to rest" logic of the evaluation and the service brakes with the same update
(:func:`brake_step`); :func:`brake_distance` is the closed form of how far that braking carries, and
:func:`rest_pose` where it ends. Each function takes the backend first (:mod:`services.planner.ops`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from services.planner.ops import VECTOR, Ops
from shared.geometry import wrap_pi_array
from shared.params import PlannerParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def speed_next(ops: Ops, v: Any, a_v: Any, p: PlannerParams) -> Any:
    """Equation 5: v_{t+1} = sat(v_t + a_v dt, v_min, v_max)."""
    return ops.clip(v + a_v * p.dt_s, p.v_min_mps, p.v_max_mps)


def omega_next(ops: Ops, w: Any, a_w: Any, p: PlannerParams, omega_zero: Any = None) -> Any:
    """Equation 5: omega_{t+1} = sat(omega_t + a_omega dt, omega_min, omega_max).

    ``omega_zero`` (per environment) is the evaluation-time zero-lock clamp omega_{t+1} = 0.
    """
    w1 = ops.clip(w + a_w * p.dt_s, p.omega_min_radps, p.omega_max_radps)
    return w1 if omega_zero is None else ops.where(omega_zero, 0.0, w1)


def pose_next(
    ops: Ops, x: Any, y: Any, theta: Any, v1: Any, w1: Any, p: PlannerParams
) -> tuple[Any, Any, Any]:
    """Equation 5: the pose moves with the new speeds v_{t+1}, omega_{t+1} and the old heading theta_t."""
    dt = p.dt_s
    return x + v1 * ops.cos(theta) * dt, y + v1 * ops.sin(theta) * dt, ops.wrap(theta + w1 * dt)


def kinematics(
    ops: Ops,
    x: Any,
    y: Any,
    theta: Any,
    v: Any,
    w: Any,
    a_v: Any,
    a_w: Any,
    p: PlannerParams,
    omega_zero: Any = None,
) -> tuple[Any, Any, Any, Any, Any]:
    """Equation 5, whole: (x, y, theta, v, omega)_{t+1} from the state and the accelerations."""
    v1 = speed_next(ops, v, a_v, p)
    w1 = omega_next(ops, w, a_w, p, omega_zero)
    x1, y1, th1 = pose_next(ops, x, y, theta, v1, w1, p)
    return x1, y1, th1, v1, w1


def executed_a_omega(ops: Ops, w: Any, w1: Any, a_w: Any, omega_zero: Any, p: PlannerParams) -> Any:
    """The angular acceleration equation 5 executed: under the zero-lock clamp, what brought omega to 0."""
    return ops.where(omega_zero, (w1 - w) / p.dt_s, a_w)


# --- braking to rest ------------------------------------------------------------------------------


def brake_step(ops: Ops, v: Any, w: Any, p: PlannerParams) -> tuple[Any, Any]:
    """One step of the post-goal brake: v toward 0 at the admissible deceleration, omega toward 0 likewise."""
    dv = -p.a_v_min_mps2 * p.dt_s  # a_v_min < 0 is the admissible deceleration
    dw = p.a_omega_max_radps2 * p.dt_s
    return ops.sign(v) * ops.maximum(ops.abs(v) - dv, 0.0), w - ops.clip(w, -dw, dw)


def brake_distance(ops: Ops, speed: Any, dspeed: float, dt: float) -> Any:
    """How far a speed integrates while braking by ``dspeed`` per step to rest, this step included.

    dt * sum_{k >= 0} max(|speed| - k dspeed, 0): with equation 5 the pose moves with the new speed, so this
    is the distance (or, for omega, the angle) from the current pose to the rest pose when ``speed`` is
    v_{t+1} and every later step brakes at the limit. On the lattice speed = n dspeed it is
    dt dspeed n (n + 1) / 2.
    """
    s = ops.abs(speed)
    n = ops.ceil(s / dspeed - 1e-9)
    return dt * (n * s - dspeed * n * (n - 1.0) / 2.0)


def brake_steps_needed(v: Any, w: Any, p: PlannerParams) -> IntArray:
    """How many :func:`brake_step` calls bring (v, omega) to exactly zero."""
    nv = np.ceil(np.abs(v) / (-p.a_v_min_mps2 * p.dt_s) - 1e-9)
    nw = np.ceil(np.abs(w) / (p.a_omega_max_radps2 * p.dt_s) - 1e-9)
    return np.maximum(nv, nw).astype(np.int64)


def rest_pose(
    x: Any, y: Any, theta: Any, v: Any, w: Any, p: PlannerParams
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Where repeated :func:`brake_step` and :func:`pose_next` leave the robot, unrolled over the steps at
    once (arrays; one state is an array of one, ``ops.subset``)."""
    x, y, theta, v, w = (VECTOR.vec(a) for a in (x, y, theta, v, w))
    if x.size == 0:
        return x, y, theta
    n = int(brake_steps_needed(v, w, p).max(initial=0))
    if n == 0:
        return x, y, theta
    k = np.arange(1, n + 1)
    dv = -p.a_v_min_mps2 * p.dt_s
    dw = p.a_omega_max_radps2 * p.dt_s
    vk = np.sign(v)[:, None] * np.maximum(np.abs(v)[:, None] - k * dv, 0.0)
    wk = np.sign(w)[:, None] * np.maximum(np.abs(w)[:, None] - k * dw, 0.0)
    # heading before step k: theta + dt * sum_{j < k} omega_j (the pose moves with the old heading)
    heading = theta[:, None] + p.dt_s * np.concatenate(
        [np.zeros((len(w), 1)), np.cumsum(wk, axis=1)[:, :-1]], 1
    )
    x1 = x + p.dt_s * np.sum(vk * np.cos(heading), axis=1)
    y1 = y + p.dt_s * np.sum(vk * np.sin(heading), axis=1)
    th1 = wrap_pi_array(theta + p.dt_s * np.sum(wk, axis=1))
    return x1, y1, th1


# --- the parking turn at the safe site (issue 11) ---------------------------------------------------------

# decision (issue 11): the slowest turn rate the parking turn commands while its heading error is above half
# the tolerance. Below about 2 v_s / B = 0.011 rad/s the drives do not turn the robot at all (``goalreach
# bench turn``: 0.0012 rad/s achieved at 0.010 commanded on asphalt); 0.03 rad/s turns it at 0.019 rad/s on
# asphalt and 0.005 rad/s on soft soil (same bench, seed 0), and braking it to zero at the 0.02 rad/s^2
# limit carries the reference 0.0225 rad further, under the 0.05 rad tolerance. A module constant, not a
# ``PlannerParams`` field: every field of that group is in the shipped Q-tables' fingerprint
# (``tables.params_fingerprint``), so a new one would orphan them without changing what they learned.
PARK_OMEGA_MIN_RADPS = 0.03


def park_turn_step(w: float, heading_error_rad: float, tol_rad: float, p: PlannerParams) -> float:
    """One step of the turn in place to a parking heading (v = 0): the next omega reference.

    The wanted rate is the one that can still be braked to zero at the angular-acceleration limit before the
    heading error is used up, sign(e) min(omega_max, max(``PARK_OMEGA_MIN_RADPS``, sqrt(2 a_omega |e|))),
    and zero once |e| <= tol / 2; omega moves toward it by at most a_omega dt per step and stays within
    [omega_min, omega_max]. Computed from the measured heading every step, so a robot that turns slower than
    its reference (slip) is carried on rather than stopped short. One state, Python floats.
    """
    e = heading_error_rad
    a = p.a_omega_max_radps2
    if abs(e) <= 0.5 * tol_rad:
        wanted = 0.0
    else:
        rate = min(p.omega_max_radps, max(PARK_OMEGA_MIN_RADPS, (2.0 * a * abs(e)) ** 0.5))
        wanted = rate if e > 0.0 else -rate
    dw = a * p.dt_s
    # Exactly the wanted rate once it is within one step: a turn ends at omega = 0.0, not at a rounding rest.
    w1 = wanted if abs(wanted - w) <= dw else w + (dw if wanted > w else -dw)
    return min(p.omega_max_radps, max(p.omega_min_radps, w1))
