"""The table 9 variants: the paper's eight designs, and our governor ablations only where they differ."""

from __future__ import annotations

import numpy as np

from services.planner.governors import admissible_actions
from services.planner.ops import VECTOR
from services.planner.policy_side import PolicySide, ZeroLock, profile_side
from services.planner.reward import ALL_TERMS
from services.planner.variants import GOVERNOR_VARIANTS, VARIANTS, variant, variants_for
from shared.params import load_params

P = load_params("paper").planner
GOV = load_params("planner_governed").planner


def one(value: float) -> np.ndarray:
    return np.array([value], dtype=np.float64)


def test_paper_profile_has_no_governors_and_the_paper_ablations() -> None:
    side = profile_side(P)
    assert not side.stop_governor and not side.turn_governor
    assert admissible_actions(VECTOR, one(1.0), one(0.1), one(0.1), one(0.0), P, side) is None
    assert variants_for(P) == [name for name in VARIANTS if name not in GOVERNOR_VARIANTS]
    assert len(variants_for(P)) == 8
    assert set(variants_for(GOV)) >= {"NoGovernors", "NoStopGovernor", "NoTurnGovernor"}
    no_side = variant("NoPolicySideLogic_ButRewards").execution_side(GOV)
    assert no_side == PolicySide(False, ZeroLock.OFF, False, False), "no policy-side logic at all"


def test_hysteresis_ablation_drops_the_clamp_and_its_spin_penalty() -> None:
    no_hyst = variant("NoHysteresis")
    assert "hyst" not in no_hyst.terms and not no_hyst.training_side(P).hysteresis
    assert variant("NoAngularAntiOscRewards").terms == frozenset(ALL_TERMS) - {
        "omega",
        "hyst",
        "flip",
        "stop",
        "sign",
    }
    assert variant("Full").training_side(P).zero_lock is ZeroLock.BRAKE
    assert variant("Full").execution_side(P).zero_lock is ZeroLock.CLAMP
