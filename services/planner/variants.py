"""The planner designs of the paper's table 9 (section 2's ablations): which reward terms (eq. 8-9) each
trains with and which policy-side mechanisms act, plus our governor ablations.

"Hysteresis" is the a_omega clamp *and* its spin penalty r_hyst (k_ws is "Hys. spin penalty gain" in table
3), so NoHysteresis drops both; the reward ablations keep the run-time mechanisms (services/planner/README.md,
"Decisions").
"""

from __future__ import annotations

from dataclasses import dataclass

from services.planner.errors import PlannerError
from services.planner.policy_side import PolicySide, ZeroLock, profile_side
from services.planner.reward import ALL_TERMS, TASK_TERMS
from shared.params import PlannerParams

ANGULAR_ANTI_OSC = frozenset({"omega", "hyst", "flip", "stop", "sign"})
HEADING_MONOTONICITY = frozenset({"inc", "stall"})
POTENTIAL = frozenset(TASK_TERMS) | {"theta", "goal", "rest"}


@dataclass(frozen=True)
class Variant:
    """A planner design for table 9: the reward terms it trains with and its policy-side logic."""

    name: str
    terms: frozenset[str] = frozenset(ALL_TERMS)
    hysteresis: bool = True
    zero_lock: bool = True
    # ours: keep the profile's governors (where the profile turns them on)
    stop_governor: bool = True
    turn_governor: bool = True

    def side(self, p: PlannerParams, zero_lock: ZeroLock) -> PolicySide:
        return profile_side(
            p,
            hysteresis=self.hysteresis,
            zero_lock=zero_lock if self.zero_lock else ZeroLock.OFF,
            stop_governor=self.stop_governor,
            turn_governor=self.turn_governor,
        )

    def training_side(self, p: PlannerParams) -> PolicySide:
        return self.side(p, ZeroLock.BRAKE)

    def execution_side(self, p: PlannerParams) -> PolicySide:
        return self.side(p, ZeroLock.CLAMP)


_ALL = frozenset(ALL_TERMS)
VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("Full"),
        Variant("NoZeroLock", zero_lock=False),
        # "hysteresis" is the a_omega clamp and its spin penalty r_hyst (k_ws, "Hys. spin penalty gain").
        Variant("NoHysteresis", terms=_ALL - {"hyst"}, hysteresis=False),
        Variant("NoZeroLock_NoHysteresis", terms=_ALL - {"hyst"}, hysteresis=False, zero_lock=False),
        Variant("NoAngularAntiOscRewards", terms=_ALL - ANGULAR_ANTI_OSC),
        Variant("NoHeadingMonotonicityRewards", terms=_ALL - HEADING_MONOTONICITY),
        Variant("TaskOnly_or_PotentialOnly", terms=POTENTIAL),
        # the reward terms stay (r_hyst included); every run-time mechanism goes (the governors too)
        Variant(
            "NoPolicySideLogic_ButRewards",
            hysteresis=False,
            zero_lock=False,
            stop_governor=False,
            turn_governor=False,
        ),
        # ours, only for profiles with the governors
        Variant("NoGovernors", stop_governor=False, turn_governor=False),
        Variant("NoStopGovernor", stop_governor=False),
        Variant("NoTurnGovernor", turn_governor=False),
    )
}
GOVERNOR_VARIANTS = ("NoGovernors", "NoStopGovernor", "NoTurnGovernor")


def variants_for(p: PlannerParams) -> list[str]:
    """The table 9 variants of a profile: the paper's eight, plus the governor ablations that differ from
    Full and from each other for it (none for the paper's profile)."""
    names = [name for name in VARIANTS if name not in GOVERNOR_VARIANTS]
    if p.stop_governor or p.turn_governor:
        names.append("NoGovernors")
    if p.stop_governor and p.turn_governor:
        names += ["NoStopGovernor", "NoTurnGovernor"]
    return names


def variant(name: str) -> Variant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise PlannerError(f"unknown variant {name!r}; expected one of {', '.join(VARIANTS)}") from None
