"""The tracking bench (tables 12 and 13): references, metrics, determinism, and the issue's targets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.actuator.bench import (
    CONTROLLERS,
    STEP_MPS,
    PiController,
    Run,
    bench_tracking,
    planner_profile,
    step_metrics,
    step_profile,
    tune_pi,
)
from services.actuator.ffmap import load_maps
from shared.params import load_params

PARAMS = load_params("paper")
TABLE12 = (
    "side_rmse_mps",
    "linear_rmse_mps",
    "angular_rmse_radps",
    "max_side_error_mps",
    "overshoot_mps",
    "steady_state_error_mps",
)
TABLE13 = ("peak_time_s", "max_overshoot_mps", "settling_time_s", "steady_state_error_mps")


def test_planner_profile_respects_the_planners_limits() -> None:
    pl = PARAMS.planner
    for seed in range(5):
        p = planner_profile(seed, 120.0, PARAMS)
        v, w = p.v_mps[::5], p.omega_radps[::5]  # the planner's 20 Hz samples
        assert v.min() >= 0.0 and v.max() <= pl.v_max_mps + 1e-12
        assert np.abs(w).max() <= pl.omega_max_radps + 1e-12
        assert np.abs(np.diff(v)).max() <= pl.a_v_max_mps2 * 0.05 + 1e-12
        assert np.abs(np.diff(w)).max() <= pl.a_omega_max_radps2 * 0.05 + 1e-12
        assert v.max() > 0.2 and np.abs(w).max() > 0.1, "the profile should use most of the envelope"
        assert (v == 0).mean() > 0.1, "turns in place and stops at goals"


def test_step_reference_is_a_ramp_at_the_acceleration_limit() -> None:
    s = step_profile(PARAMS)
    assert s.v_mps[-1] == STEP_MPS and np.all(s.omega_radps == 0)
    assert np.diff(s.v_mps).max() == pytest.approx(PARAMS.planner.a_v_max_mps2 * 0.01)


def synthetic_run(speed: np.ndarray, final: float, dt: float = 0.01) -> Run:
    n = len(speed)
    wheel = np.repeat(speed[:, None], 4, axis=1)
    ref = np.full((n, 4), final)
    t = np.arange(1, n + 1) * dt
    return Run("x", "asphalt", t, ref[:, 0], np.zeros(n), ref, wheel, np.zeros((n, 4)))


def test_step_metrics_on_a_known_response() -> None:
    t = np.arange(1, 1001) * 0.01
    speed = 0.3 * (1 - np.exp(-t / 0.5)) + 0.05 * np.exp(-((t - 3.0) ** 2) / 0.1)
    m = step_metrics(synthetic_run(speed, 0.3), start_s=0.0)
    assert m["peak_time_s"] == pytest.approx(3.0, abs=0.05)
    assert m["max_overshoot_mps"] == pytest.approx(float(speed.max() - 0.3))
    assert m["settling_time_s"] is not None and 3.0 < m["settling_time_s"] < 4.0
    assert m["steady_state_error_mps"] < 1e-6
    never = step_metrics(synthetic_run(np.full(1000, 0.25), 0.3), start_s=0.0)
    assert never["settling_time_s"] is None and never["steady_state_error_mps"] == pytest.approx(0.05)


def test_pi_anti_windup_stops_integrating_in_saturation() -> None:
    pi = PiController(0.5, 10.0, 0.01, 1.0, (4,))
    for _ in range(1000):
        u = pi.step(np.zeros(4), np.full(4, 5.0))  # unreachable reference
    assert np.all(u == 1.0) and np.all(np.abs(pi.integ) < 1.0)


@pytest.fixture(scope="module")
def maps():
    return load_maps()


def test_bench_reports_every_metric_and_is_deterministic(maps) -> None:
    a = bench_tracking("soft", PARAMS, maps, seconds=20.0, pi_gains=(1.0, 3.0))
    b = bench_tracking("soft", PARAMS, maps, seconds=20.0, pi_gains=(1.0, 3.0))
    assert a == b
    assert set(a["controllers"]) == set(CONTROLLERS)
    for name, m in a["controllers"].items():
        for key in TABLE12:
            assert math.isfinite(m[key]), f"{name}: {key} = {m[key]}"
        assert set(m["step"]) == set(TABLE13)


@pytest.mark.slow
def test_ff_fb_beats_its_parts_and_the_tuned_pi_on_both_terrains(maps, tmp_path) -> None:
    """The issue's targets: FF+FB side RMSE <= 1/4 of FF-only's and of FB-only's, steady-state error
    <= 0.006 m/s, and lower side RMSE than the tuned PI baseline."""
    tuning = tune_pi(PARAMS, 90.0)
    for terrain in ("asphalt", "soft"):
        r = bench_tracking(terrain, PARAMS, maps, plots=tmp_path, pi_gains=(tuning["kp"], tuning["ki"]))
        c = r["controllers"]
        ff_fb = c["ff_fb"]["side_rmse_mps"]
        assert ff_fb <= 0.25 * c["ff_only"]["side_rmse_mps"], f"{terrain}: {r['ratios']}"
        assert ff_fb <= 0.25 * c["fb_only"]["side_rmse_mps"], f"{terrain}: {r['ratios']}"
        assert ff_fb < c["pi"]["side_rmse_mps"], f"{terrain}: {r['ratios']}"
        assert c["ff_fb"]["steady_state_error_mps"] <= 0.006
        assert c["ff_fb"]["step"]["steady_state_error_mps"] <= 0.006
        assert all(p.endswith(".png") for p in r["plots"])
