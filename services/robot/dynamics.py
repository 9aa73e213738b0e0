"""Equations of motion of the simulated robot, written once for a scalar and a batched backend.

Each function takes an ``ops`` namespace: :data:`SCALAR` (``math`` on Python floats, fastest for the one
robot of the robot service, where numpy's per-call overhead would dominate) or :data:`VECTOR` (numpy on
arrays, for thousands of robots at once in data collection and evaluation). The arithmetic is the same code
in both cases; a test checks that the two backends agree.

Per wheel (state: spool position x, load pressure dp, wheel speed w):

    x'       = (u_sat - x) / lag                                  (drive-unit lag)
    q_pump   = q_max sign(x) (max(|x| - deadband, 0) / (1 - deadband))^n   (overlap, metering)
    C_h dp'  = q_pump - k_m w - c_leak (1 + |dp| / p_ref) dp        (compressibility, leakage)
    |dp|    <= p_relief                                               (relief valves)
    J w'     = eta k_m dp - b w - r F - T_brake                        (gearbox, wheel)
    F        = mu N tanh((r w - v_ground) / v_slip)                    (traction with slip)

Body (forward speed v, yaw rate omega, pose x, y, theta), with the ICR-expanded arm a = chi B / 2:

    m v'       = sum F - c_rr m g tanh(v / v_eps)
    I_z omega' = a (F_right - F_left) - mu_lat m g L / 2 tanh(omega / omega_eps)
    v_ground   = v -/+ a omega (left / right)

Traction, brakes, rolling and turning resistance are stiff (their slopes are steep near zero speed), so the
wheel and body updates are linearly implicit in their own speed (a Rosenbrock-Euler step); the rest is
explicit. The pose update is semi-implicit like the paper's equation 5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from services.robot.model import GRAVITY_MPS2, RobotParams, TerrainParams, WheelDrives

# Regularisation speeds of the Coulomb-like terms: below these the resistances fade linearly, so a robot at
# rest does not chatter. Small enough that creep under a held load stays below a millimetre per second.
BRAKE_W_EPS_RADPS = 0.005
ROLL_V_EPS_MPS = 0.005
TURN_OMEGA_EPS_RADPS = 0.005
# A stuck (seized) wheel: brake torque far above anything the drive can apply.
STUCK_BRAKE_NM = 1.0e5
# A drive with power loss: its pump gives no flow and its motor ports are short-circuited.
BYPASS_LEAK_M3PS_PER_PA = 1.0e-9


def _sign_f(x: float) -> float:
    return (x > 0.0) - (x < 0.0)


def _clip_f(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _where_f(cond: Any, a: Any, b: Any) -> Any:
    return a if cond else b


SCALAR = SimpleNamespace(
    tanh=math.tanh,
    abs=abs,
    sign=_sign_f,
    clip=_clip_f,
    maximum=max,
    cos=math.cos,
    sin=math.sin,
    where=_where_f,
)
VECTOR = SimpleNamespace(
    tanh=np.tanh,
    abs=np.abs,
    sign=np.sign,
    clip=np.clip,
    maximum=np.maximum,
    cos=np.cos,
    sin=np.sin,
    where=np.where,
)


@dataclass(frozen=True)
class WheelConsts:
    """Constants of one drive (floats) or of all drives (arrays broadcast over robots)."""

    deadband: Any
    a_lag: Any  # 1 - exp(-dt / lag): exact first-order lag over one physics step
    metering_exponent: Any
    q_max_m3ps: Any
    eta_k_m: Any  # torque per Pa at the wheel
    k_m: float
    dt_over_c_h: float  # dt * bulk modulus / volume
    leakage: Any
    leak_ref_pa: float
    relief_pa: float
    viscous: float
    inertia: float
    radius: float
    brake_nm: float
    dt: float


def wheel_consts(params: RobotParams, drives: WheelDrives, index: int | None) -> WheelConsts:
    """Constants of wheel ``index`` as floats, or of all four as (4,) arrays when ``index`` is None."""
    d, b, dt = params.drive, params.body, params.physics_dt_s

    def pick(arr: np.ndarray) -> Any:
        return float(arr[index]) if index is not None else arr.copy()

    k_m = d.k_m_m3_per_rad
    return WheelConsts(
        deadband=pick(drives.deadband),
        a_lag=pick(1.0 - np.exp(-dt / drives.lag_s)),
        metering_exponent=pick(drives.metering_exponent),
        q_max_m3ps=pick(drives.q_max_m3ps),
        eta_k_m=pick(drives.gear_efficiency * k_m),
        k_m=k_m,
        dt_over_c_h=dt * d.bulk_modulus_pa / d.circuit_volume_m3,
        leakage=pick(drives.leakage_m3ps_per_pa),
        leak_ref_pa=d.leakage_growth_ref_pa,
        relief_pa=d.relief_pressure_pa,
        viscous=d.viscous_nms_per_rad,
        inertia=b.wheel_inertia_kgm2,
        radius=b.wheel_radius_m,
        brake_nm=d.brake_torque_nm,
        dt=dt,
    )


@dataclass(frozen=True)
class GroundConsts:
    """Terrain-dependent constants (floats, or arrays of shape (N,) / (N, 1) for a batch)."""

    traction_n: Any  # mu_peak * wheel load
    slip_speed: Any
    rolling_n: Any  # c_rr m g
    turn_nm: Any  # mu_lat m g L / 2
    arm_m: Any  # chi B / 2


def ground_consts(params: RobotParams, terrain: TerrainParams) -> GroundConsts:
    b = params.body
    weight = b.mass_kg * GRAVITY_MPS2
    return GroundConsts(
        traction_n=terrain.traction_peak * weight / 4.0,
        slip_speed=terrain.slip_speed_mps,
        rolling_n=terrain.rolling_resistance * weight,
        turn_nm=terrain.lateral_friction * weight * b.wheelbase_m / 2.0,
        arm_m=terrain.icr_factor * b.track_m / 2.0,
    )


def wheel_step(
    ops: Any,
    c: WheelConsts,
    x: Any,
    dp: Any,
    w: Any,
    u_sat: Any,
    v_ground: Any,
    traction_n: Any,
    slip_speed: Any,
    brake_nm: Any,
    flow_scale: Any,
    bypass: Any,
) -> tuple[Any, Any, Any, Any, Any]:
    """Advance one drive by one physics step; return (x, dp, w, traction force, its slope in slip)."""
    x = x + c.a_lag * (u_sat - x)
    opening = ops.maximum(ops.abs(x) - c.deadband, 0.0) / (1.0 - c.deadband)
    q_pump = flow_scale * c.q_max_m3ps * ops.sign(x) * opening**c.metering_exponent
    leak = c.leakage * (1.0 + ops.abs(dp) / c.leak_ref_pa) + bypass
    # Implicit in the leakage term: a short-circuited (power-loss) drive leaks far faster than one step.
    dp = (dp + c.dt_over_c_h * (q_pump - c.k_m * w)) / (1.0 + c.dt_over_c_h * leak)
    dp = ops.clip(dp, -c.relief_pa, c.relief_pa)

    th = ops.tanh((c.radius * w - v_ground) / slip_speed)
    force = traction_n * th
    slope = traction_n / slip_speed * (1.0 - th * th)
    tb = ops.tanh(w / BRAKE_W_EPS_RADPS)
    torque = c.eta_k_m * dp - c.viscous * w - c.radius * force - brake_nm * tb
    stiffness = c.viscous + c.radius * c.radius * slope + brake_nm / BRAKE_W_EPS_RADPS * (1.0 - tb * tb)
    w_new = w + c.dt * torque / (c.inertia + c.dt * stiffness)
    force = force + slope * c.radius * (w_new - w)
    return x, dp, w_new, force, slope


def body_step(
    ops: Any,
    params: RobotParams,
    g: GroundConsts,
    v: Any,
    omega: Any,
    px: Any,
    py: Any,
    theta: Any,
    force_left: Any,
    force_right: Any,
    slope_sum: Any,
    dt: float,
) -> tuple[Any, Any, Any, Any, Any]:
    """Advance the body by one physics step given the summed side forces and traction slopes."""
    b = params.body
    th_v = ops.tanh(v / ROLL_V_EPS_MPS)
    fx = force_left + force_right - g.rolling_n * th_v
    kx = slope_sum + g.rolling_n / ROLL_V_EPS_MPS * (1.0 - th_v * th_v)
    v = v + dt * fx / (b.mass_kg + dt * kx)

    th_w = ops.tanh(omega / TURN_OMEGA_EPS_RADPS)
    mz = g.arm_m * (force_right - force_left) - g.turn_nm * th_w
    kz = g.arm_m * g.arm_m * slope_sum + g.turn_nm / TURN_OMEGA_EPS_RADPS * (1.0 - th_w * th_w)
    omega = omega + dt * mz / (b.yaw_inertia_kgm2 + dt * kz)

    px = px + v * ops.cos(theta) * dt
    py = py + v * ops.sin(theta) * dt
    theta = theta + omega * dt
    return v, omega, px, py, theta
