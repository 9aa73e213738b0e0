"""The covisibility-window check of a loop: two keyframes agree when one correction moves both onto the
candidate's map (ORB-SLAM3's verification in the covisibility window, services/localization/slam.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.localization.slam import SlamParams, correction_gap
from services.localization.slam_eval import planar


def test_keyframes_corrected_by_the_same_loop_agree() -> None:
    drift = planar(0.20, -0.05, 0.03)  # what the loop corrects: accumulated drift of 0.2 m, 0.03 rad
    query, other = planar(0.1, 0.0, 0.4), planar(0.3, 0.2, 0.5)  # neighbours in the drifted map
    gap_m, gap_rad = correction_gap(query, drift @ query, other, drift @ other)
    assert gap_m == pytest.approx(0.0, abs=1e-12) and gap_rad == pytest.approx(0.0, abs=1e-7)


def test_a_covisible_keyframe_with_another_correction_disagrees_beyond_the_bounds() -> None:
    p = SlamParams()
    query, other = planar(0.1, 0.0, 0.4), planar(0.3, 0.2, 0.5)
    good, bad = planar(0.20, -0.05, 0.03), planar(0.20, 0.05, 0.03)  # 10 cm apart: a false match
    gap_m, gap_rad = correction_gap(query, good @ query, other, bad @ other)
    assert gap_m > p.loop_agree_m, "a correction 10 cm off must not confirm the loop"
    turned = planar(0.20, -0.05, 0.03 + 0.05)
    _, gap_rad = correction_gap(query, good @ query, other, turned @ other)
    assert gap_rad == pytest.approx(0.05, abs=1e-9) and gap_rad > p.loop_agree_rad
    # Within the bounds: a few mm and a milliradian, as measured on the field returns (5.7 mm, 0.0014 rad).
    near = planar(0.204, -0.05, 0.031)
    gap_m, gap_rad = correction_gap(query, good @ query, other, near @ other)
    assert gap_m <= p.loop_agree_m and gap_rad <= p.loop_agree_rad
    assert math.isfinite(gap_m)
    assert np.allclose(planar(0, 0, 0), np.eye(4))
