"""The paper's policy-side mechanisms (section 2, last paragraph): hysteresis and zero-lock.

* hysteresis: when the agent is aligned and turns slowly (|e_t| < e_db, |omega_t| < omega_db), the angular
  acceleration is clamped to a_omega = 0;
* zero-lock, in the goal neighbourhood |e_t| <= e_lock, d_t <= d_lock: in training a bounded braking
  command drives omega toward zero within the acceleration limits (:attr:`ZeroLock.BRAKE`); at evaluation
  and in the service a hard clamp omega_{t+1} = 0 while v still follows a_v (:attr:`ZeroLock.CLAMP`).

:class:`PolicySide` says which mechanisms act, the paper's and our governors
(:mod:`services.planner.governors`); :func:`services.planner.decision.apply_policy_side` applies them in
order. Each function takes the backend first (:mod:`services.planner.ops`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from services.planner.kinematics import omega_next
from services.planner.ops import Ops
from shared.params import PlannerParams


class ZeroLock(StrEnum):
    """How zero-lock acts in the goal neighbourhood |e| <= e_lock, d <= d_lock."""

    OFF = "off"
    BRAKE = "brake"  # training: a bounded braking command drives omega toward zero within the limits
    CLAMP = "clamp"  # evaluation and service: a hard clamp omega_{t+1} = 0; v still follows a_v


@dataclass(frozen=True)
class PolicySide:
    """Which policy-side mechanisms act.

    Hysteresis and zero-lock are the paper's; the two governors are ours (off unless a profile turns them
    on, :func:`profile_side`).
    """

    hysteresis: bool = True
    zero_lock: ZeroLock = ZeroLock.CLAMP
    stop_governor: bool = False
    turn_governor: bool = False
    governed: bool = field(init=False, repr=False, compare=False)  # either governor

    def __post_init__(self) -> None:
        object.__setattr__(self, "governed", self.stop_governor or self.turn_governor)


def profile_side(
    p: PlannerParams,
    *,
    hysteresis: bool = True,
    zero_lock: ZeroLock = ZeroLock.CLAMP,
    stop_governor: bool = True,
    turn_governor: bool = True,
) -> PolicySide:
    """The policy-side logic of a profile: the paper's two mechanisms, plus the governors it turns on.

    ``stop_governor`` / ``turn_governor`` False drop a governor the profile has; they never add one.
    """
    return PolicySide(
        hysteresis, zero_lock, stop_governor and p.stop_governor, turn_governor and p.turn_governor
    )


def aligned(ops: Ops, e: Any, p: PlannerParams) -> Any:
    """|e_t| < e_db: the heading half of the hysteresis condition."""
    return ops.abs(e) < p.e_db_rad


def in_lock_zone(ops: Ops, d: Any, e: Any, p: PlannerParams) -> Any:
    """The zero-lock neighbourhood |e_t| <= e_lock, d_t <= d_lock."""
    return (ops.abs(e) <= p.e_lock_rad) & (d <= p.d_lock_m)


def bounded_brake(ops: Ops, w: Any, p: PlannerParams) -> Any:
    """Zero-lock's bounded braking a_omega = -sat(omega_t / dt, a_omega_min, a_omega_max): omega to zero in
    one step where the limit allows, else at the limit."""
    return -ops.clip(w / p.dt_s, p.a_omega_min_radps2, p.a_omega_max_radps2)


def hysteresis(ops: Ops, a_w: Any, e: Any, w: Any, p: PlannerParams) -> tuple[Any, Any]:
    """a_omega = 0 when |e_t| < e_db and |omega_t| < omega_db; returns (a_omega, active).

    *Active*: the condition holds and it changed the action (what tables 9 and 10 count).
    """
    hold = aligned(ops, e, p) & (ops.abs(w) < p.omega_db_radps)
    return ops.where(hold, 0.0, a_w), hold & (a_w != 0.0)


def zero_lock(
    ops: Ops, mode: ZeroLock, a_w: Any, d: Any, e: Any, w: Any, p: PlannerParams
) -> tuple[Any, Any, Any]:
    """Zero-lock in the goal neighbourhood; returns (a_omega, omega_zero, active).

    BRAKE replaces a_omega by :func:`bounded_brake`; CLAMP keeps it and sets ``omega_zero`` (equation 5 then
    gives omega_{t+1} = 0). *Active*: it changed the transition.
    """
    lock = in_lock_zone(ops, d, e, p)
    if not ops.any(lock):
        return a_w, lock, lock
    if mode is ZeroLock.BRAKE:
        a_brake = bounded_brake(ops, w, p)
        return ops.where(lock, a_brake, a_w), ops.false_like(a_w), lock & (a_brake != a_w)
    return a_w, lock, lock & (omega_next(ops, w, a_w, p) != 0.0)
