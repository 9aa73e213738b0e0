"""Planar geometry used across layers: angle wrapping, saturation and skid-steer side/body speeds.

The skid-steer conversions are the controller's nominal kinematics (BRIEF section 6):
v = (v_R + v_L) / 2 and omega = (v_R - v_L) / B. The simulated robot's true kinematics add an
instantaneous-centre-of-rotation expansion factor on top of this; the controllers never see it.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import numpy.typing as npt

ArrayOrFloat = TypeVar("ArrayOrFloat", float, npt.NDArray[np.float64])

TWO_PI = 2.0 * math.pi


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi). The paper's wrap_pi operator."""
    wrapped = (angle_rad + math.pi) % TWO_PI - math.pi
    # Floating-point modulo can return exactly pi for inputs a hair below -pi; fold it back.
    return -math.pi if wrapped >= math.pi else wrapped


def wrap_pi_array(angle_rad: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Vectorised wrap_pi for numpy arrays, same convention ([-pi, pi))."""
    wrapped = np.mod(angle_rad + np.pi, TWO_PI) - np.pi
    return np.where(wrapped >= np.pi, -np.pi, wrapped)


def sat(value: float, lower: float, upper: float) -> float:
    """The paper's sat(value, lower, upper) operator: clamp to [lower, upper]."""
    if lower > upper:
        raise ValueError(f"sat: lower bound {lower} exceeds upper bound {upper}")
    return min(max(value, lower), upper)


def body_to_sides(v_mps: float, omega_radps: float, track_m: float) -> tuple[float, float]:
    """Body (v, omega) to nominal (left, right) side speeds in m/s."""
    half = 0.5 * omega_radps * track_m
    return v_mps - half, v_mps + half


def sides_to_body(v_left_mps: float, v_right_mps: float, track_m: float) -> tuple[float, float]:
    """Nominal (left, right) side speeds to body (v, omega)."""
    return 0.5 * (v_right_mps + v_left_mps), (v_right_mps - v_left_mps) / track_m


def heading_error(x_m: float, y_m: float, theta_rad: float, goal_x_m: float, goal_y_m: float) -> float:
    """e = wrap_pi(atan2(y_g - y, x_g - x) - theta), the paper's equation 2."""
    return wrap_pi(math.atan2(goal_y_m - y_m, goal_x_m - x_m) - theta_rad)


def distance(x_m: float, y_m: float, goal_x_m: float, goal_y_m: float) -> float:
    """Euclidean distance to the goal, the paper's d_t."""
    return math.hypot(goal_x_m - x_m, goal_y_m - y_m)


def safety_circle(
    start_x_m: float, start_y_m: float, goal_x_m: float, goal_y_m: float, zeta_m: float
) -> tuple[float, float, float]:
    """Centre and radius O of a segment's safety circle (paper's section 3.2).

    Centre at the midpoint of start and goal, radius half the segment length plus the safety offset.
    The paper writes it with the start reset to (0, 0); we keep world coordinates.
    """
    cx = 0.5 * (start_x_m + goal_x_m)
    cy = 0.5 * (start_y_m + goal_y_m)
    radius = zeta_m + 0.5 * math.hypot(goal_x_m - start_x_m, goal_y_m - start_y_m)
    return cx, cy, radius
