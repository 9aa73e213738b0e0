"""The sharp-turn drives of `goalreach eval slam-turns`: seeded, inside the free area, sharp, and measured."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from services.camera.world import default_keep_out
from services.localization.slam_turns import DT_S, INSET_M, _ints, _terrains, drift_pct, turns_path


@pytest.mark.parametrize("seed", range(8))
def test_a_drive_stays_inside_the_free_area_and_turns_sharply(seed: int) -> None:
    path, summary = turns_path(seed, length_m=80.0)
    area = default_keep_out()
    assert np.all(path[:, 0] >= area.x_min + INSET_M - 1e-9) and np.all(path[:, 0] <= area.x_max - INSET_M)
    assert np.all(path[:, 1] >= area.y_min + INSET_M - 1e-9) and np.all(path[:, 1] <= area.y_max - INSET_M)
    steps = np.hypot(np.diff(path[:, 0]), np.diff(path[:, 1]))
    assert steps.max() <= 1.0 * DT_S + 1e-9, "never faster than v"
    assert np.abs(np.diff(path[:, 2])).max() <= 0.6 * DT_S + 1e-9, "never turns faster than the yaw rate"
    assert steps.sum() >= 80.0 - 1e-6
    assert summary["turns"] >= 5 and math.degrees(summary["turned_rad"]) / summary["turns"] >= 50.0
    assert tuple(path[0]) == (0.0, 0.0, math.pi / 2)


def test_the_same_seed_gives_the_same_drive_and_another_seed_another() -> None:
    a, _ = turns_path(3)
    b, _ = turns_path(3)
    c, _ = turns_path(4)
    assert np.array_equal(a, b)
    assert a.shape != c.shape or not np.allclose(a, c)


def test_bad_input_is_refused_clearly() -> None:
    with pytest.raises(ValueError, match="positive"):
        turns_path(0, length_m=0.0)
    with pytest.raises(ValueError, match="no length"):
        drift_pct(0.1, 0.0)
    assert drift_pct(0.8, 80.0) == pytest.approx(1.0)
    with pytest.raises(argparse.ArgumentTypeError):
        _ints("0,x")
    with pytest.raises(argparse.ArgumentTypeError):
        _terrains("asphalt,moon")
    assert _terrains("asphalt, soft") == ["asphalt", "soft"]
