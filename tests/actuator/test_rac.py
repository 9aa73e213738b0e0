"""The RAC law of the paper's section 3.2: control law, adaptive law, barrier saturation, boundedness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.actuator.rac import Rac, RacError, barrier
from shared.params import RacParams, load_params

PAPER = load_params("paper").rac


def test_paper_gains_are_the_papers() -> None:
    assert (PAPER.epsilon, PAPER.gamma, PAPER.delta) == (1.0, 0.01, 0.2)
    assert PAPER.chi_hat0 > 0 and PAPER.rate_hz == 100.0


def test_control_law_is_the_papers_formula() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        rac = Rac(PAPER)
        rac.chi_hat = rng.uniform(0.01, 5.0, 4)
        e = rng.uniform(-0.3, 0.3, 4)
        O = rng.uniform(0.5, 20.0)
        E = rng.uniform(0.0, 0.99 * O)
        chi = rac.chi_hat.copy()
        out = rac.step(e, E, O, 0.01)
        expected = -0.5 * PAPER.epsilon * e - PAPER.gamma * e * math.log(O / (O - E)) ** 2 * chi
        np.testing.assert_allclose(out.u_fb, expected, rtol=1e-12, atol=1e-15, err_msg=f"E {E}, O {O}")
        np.testing.assert_array_equal(out.chi_hat, chi)
        assert not out.barrier_saturated


def test_adaptive_law_matches_its_exact_solution_and_a_fine_integration() -> None:
    # Constant e and barrier: chi(t) = chi_inf + (chi0 - chi_inf) exp(-delta t / 2),
    # chi_inf = 2 gamma e^2 B / delta.
    e, E, O = 0.2, 3.0, 4.0
    B = math.log(O / (O - E)) ** 2
    rac = Rac(PAPER)
    for _ in range(1000):
        rac.step(np.full(4, e), E, O, 0.01)
    chi_inf = 2 * PAPER.gamma * e * e * B / PAPER.delta
    exact = chi_inf + (PAPER.chi_hat0 - chi_inf) * math.exp(-PAPER.delta * 10.0 / 2)
    np.testing.assert_allclose(rac.chi_hat, exact, rtol=1e-12)
    chi, dt = PAPER.chi_hat0, 1e-5
    for _ in range(round(10.0 / dt)):
        chi += dt * (-0.5 * PAPER.delta * chi + PAPER.gamma * e * e * B)
    np.testing.assert_allclose(rac.chi_hat, chi, rtol=1e-5)


def test_chi_hat_stays_positive_for_any_errors_and_steps() -> None:
    rng = np.random.default_rng(1)
    rac = Rac(PAPER)
    for _ in range(5000):
        rac.step(rng.normal(0, 0.5, 4), rng.uniform(0, 10), 10.0, float(rng.uniform(1e-4, 5.0)))
        assert np.all(rac.chi_hat > 0), rac.chi_hat


@pytest.mark.parametrize("E", [4.999, 5.0, 5.0 + 1e-12, 6.0, 1e6, math.inf, math.nan])
def test_barrier_at_or_beyond_the_boundary_saturates_and_flags(E: float) -> None:
    rac = Rac(PAPER)
    out = rac.step(np.array([0.1, -0.1, 0.2, 0.0]), E, 5.0, 0.01)
    cap = math.log(1.0 / (1.0 - PAPER.barrier_ratio_max)) ** 2
    assert out.barrier_saturated, f"E {E}: not flagged"
    assert out.barrier == pytest.approx(cap)
    assert np.all(np.isfinite(out.u_fb)) and np.all(np.isfinite(rac.chi_hat)), f"E {E}: non-finite output"


def test_barrier_grows_toward_the_boundary_and_vanishes_at_the_centre() -> None:
    values = [barrier(E, 5.0, PAPER.barrier_ratio_max).value for E in np.linspace(0, 4.99, 50)]
    assert values[0] == 0.0
    assert all(b > a for a, b in zip(values, values[1:], strict=False))
    assert not barrier(4.99, 5.0, PAPER.barrier_ratio_max).saturated


def test_no_safety_circle_means_no_barrier_term() -> None:
    rac = Rac(PAPER)
    e = np.array([0.3, -0.2, 0.1, 0.05])
    out = rac.step(e, None, None, 0.01)
    np.testing.assert_allclose(out.u_fb, -0.5 * PAPER.epsilon * e)
    assert out.barrier == 0.0 and not out.barrier_saturated


def test_bad_inputs_raise_clear_errors() -> None:
    rac = Rac(PAPER)
    with pytest.raises(RacError, match="4 tracking errors"):
        rac.step(np.zeros(3), 1.0, 2.0, 0.01)
    with pytest.raises(RacError, match="finite"):
        rac.step(np.array([0.0, math.nan, 0.0, 0.0]), 1.0, 2.0, 0.01)
    with pytest.raises(RacError, match="time step"):
        rac.step(np.zeros(4), 1.0, 2.0, 0.0)


def test_closed_loop_error_is_uniformly_ultimately_bounded() -> None:
    """A e' = u - u_FF + d with bounded d (the paper's error model): e and chi_hat stay bounded and e
    ends inside a residual set that shrinks with the disturbance bound (section 3.4)."""
    dt = 0.01
    finals = {}
    for d_star in (0.002, 0.01):
        for A in (0.05, 0.2):
            rac = Rac(PAPER)
            e = np.array([0.3, -0.3, 0.1, -0.1])
            t = 0.0
            peak = 0.0
            for _ in range(6000):
                d = d_star * np.sin(np.array([0.7, 1.3, 2.1, 0.4]) * t)
                out = rac.step(e, 2.0, 4.0, dt)
                e = e + dt * (out.u_fb + d) / A
                t += dt
                peak = max(peak, float(np.abs(e).max()))
            assert np.all(np.isfinite(e)) and peak <= 0.3 + 1e-9, f"A {A}, d* {d_star}: e grew to {peak}"
            # In the residual set |e| <~ 2 d* / eps once the transient has died.
            assert np.abs(e).max() <= 2.5 * d_star / PAPER.epsilon, f"A {A}, d* {d_star}: |e| {np.abs(e)}"
            assert np.all(rac.chi_hat < PAPER.chi_hat0), "chi_hat decays when the errors are small"
            finals[(d_star, A)] = float(np.abs(e).max())
    assert finals[(0.002, 0.2)] < finals[(0.01, 0.2)]


def test_params_reject_nonpositive_gains() -> None:
    with pytest.raises(ValueError):
        RacParams(epsilon=0.0)
    with pytest.raises(ValueError):
        RacParams(chi_hat0=-1.0)
