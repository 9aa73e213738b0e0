"""SCG as trainscg runs it: n-step convergence on quadratics, agreement with scipy's CG, stopping rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from services.actuator.scg import ScgOptions, scg

NO_STOP = {"goal": -math.inf, "min_grad": 0.0}


class Quadratic:
    """E(w) = w'Aw/2 - b'w."""

    def __init__(self, A: np.ndarray, b: np.ndarray) -> None:
        self.A, self.b = A, b
        self.calls = 0

    def loss(self, w: np.ndarray) -> float:
        return float(0.5 * w @ self.A @ w - self.b @ w)

    def loss_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        self.calls += 1
        return self.loss(w), self.A @ w - self.b


class LeastSquares:
    """E(w) = |Xw - y|^2 / m."""

    def __init__(self, X: np.ndarray, y: np.ndarray) -> None:
        self.X, self.y = X, y

    def loss(self, w: np.ndarray) -> float:
        r = self.X @ w - self.y
        return float(r @ r / len(r))

    def loss_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        r = self.X @ w - self.y
        return float(r @ r / len(r)), 2.0 * self.X.T @ r / len(r)


class LogCosh:
    """E(w) = sum log cosh(w): nearly flat far from 0, so the first quadratic-model step overshoots."""

    def loss(self, w: np.ndarray) -> float:
        return float(np.sum(np.logaddexp(w, -w) - math.log(2.0)))

    def loss_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        return self.loss(w), np.tanh(w)


def random_spd(rng: np.random.Generator, n: int, cond: float) -> np.ndarray:
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q @ np.diag(np.linspace(1.0, cond, n)) @ Q.T


def test_scg_converges_on_a_quadratic_in_at_most_n_steps() -> None:
    for seed in range(8):
        for n in (3, 4, 5, 6, 8):
            rng = np.random.default_rng(seed)
            A, b = random_spd(rng, n, cond=8.0), rng.standard_normal(n)
            w_star = np.linalg.solve(A, b)
            # The paper's sigma and lambda: the finite-difference curvature and the initial scale perturb
            # the exact CG steps a little, so "exact" means to about 1e-6 here.
            res = scg(Quadratic(A, b), np.zeros(n), ScgOptions(epochs=n, **NO_STOP))
            err = np.linalg.norm(res.w - w_star) / np.linalg.norm(w_star)
            assert res.epochs == n and res.stop_reason == "max_epochs"
            assert err < 1e-5, f"seed {seed}, n {n}: relative error {err:.2e} after n steps"
            # With a vanishing initial scale it is CG itself, exact up to rounding.
            exact = scg(Quadratic(A, b), np.zeros(n), ScgOptions(epochs=n, lambda_=1e-20, **NO_STOP))
            err_exact = np.linalg.norm(exact.w - w_star) / np.linalg.norm(w_star)
            assert err_exact < 1e-8, f"seed {seed}, n {n}: relative error {err_exact:.2e}"
            assert all(h.accepted for h in res.history), "a quadratic never rejects a step"


def test_scg_one_step_short_has_not_converged() -> None:
    """Finite termination, not luck: n - 1 steps leave a clearly larger error on distinct eigenvalues."""
    rng = np.random.default_rng(0)
    for n in (3, 4, 5, 6):
        A, b = random_spd(rng, n, cond=8.0), rng.standard_normal(n)
        w_star = np.linalg.solve(A, b)
        errs = []
        for steps in (n - 1, n):
            r = scg(Quadratic(A, b), np.zeros(n), ScgOptions(epochs=steps, lambda_=1e-20, **NO_STOP))
            errs.append(np.linalg.norm(r.w - w_star) / np.linalg.norm(w_star))
        assert errs[1] < 1e-3 * errs[0], f"n {n}: errors after n-1 and n steps {errs}"


def test_scg_agrees_with_scipy_cg_on_least_squares() -> None:
    for seed in range(5):
        rng = np.random.default_rng(seed)
        X = rng.standard_normal((60, 7)) * np.linspace(0.5, 3.0, 7)
        y = X @ rng.standard_normal(7) + 0.1 * rng.standard_normal(60)
        problem = LeastSquares(X, y)
        ours = scg(problem, np.zeros(7), ScgOptions(epochs=200, goal=-math.inf, min_grad=1e-10))
        theirs = minimize(problem.loss_grad, np.zeros(7), jac=True, method="CG", options={"gtol": 1e-12})
        w_ls = np.linalg.lstsq(X, y, rcond=None)[0]
        np.testing.assert_allclose(ours.w, theirs.x, rtol=1e-6, atol=1e-8, err_msg=f"seed {seed}")
        np.testing.assert_allclose(ours.w, w_ls, rtol=1e-6, atol=1e-8, err_msg=f"seed {seed}")
        assert ours.loss == pytest.approx(theirs.fun, rel=1e-9)
        # The loss comparison of SCG is limited by the rounding of E itself, near |g| ~ 1e-8 here.
        assert ours.history[-1].grad_norm < 1e-7


class ScriptedValidation:
    """A validation loss that follows a script and remembers the weights it was shown."""

    def __init__(self, values: list[float]) -> None:
        self.values = values
        self.seen: list[np.ndarray] = []

    def __call__(self, w: np.ndarray) -> float:
        self.seen.append(w.copy())
        return self.values[min(len(self.seen) - 1, len(self.values) - 1)]


def quadratic(n: int = 30, seed: int = 1) -> Quadratic:
    rng = np.random.default_rng(seed)
    return Quadratic(random_spd(rng, n, cond=50.0), rng.standard_normal(n))


def test_early_stopping_after_max_fail_rises_returns_the_best_weights() -> None:
    # Index 0 is the start; epochs 1-3 improve, then six rises in a row.
    val = ScriptedValidation([5.0, 4.0, 3.0, 2.5, 2.6, 2.7, 2.8, 2.9, 3.0, 3.1, 1.0])
    res = scg(quadratic(), np.zeros(30), ScgOptions(epochs=100, max_fail=6, **NO_STOP), val_loss=val)
    assert res.stop_reason == "max_fail"
    assert res.epochs == 9, "three improvements then six failures"
    assert res.best_epoch == 3 and res.best_val_loss == 2.5
    np.testing.assert_array_equal(res.w, val.seen[3])
    assert not np.array_equal(res.w, res.w_final)


def test_an_improvement_resets_the_failure_count() -> None:
    val = ScriptedValidation([5.0, 6.0, 6.0, 6.0, 6.0, 6.0, 4.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 0.0])
    res = scg(quadratic(), np.zeros(30), ScgOptions(epochs=100, max_fail=6, **NO_STOP), val_loss=val)
    assert res.stop_reason == "max_fail" and res.epochs == 12 and res.best_epoch == 6


def test_validation_ties_change_nothing() -> None:
    val = ScriptedValidation([5.0, 4.0] + [4.0] * 30)
    res = scg(quadratic(), np.zeros(30), ScgOptions(epochs=20, max_fail=6, **NO_STOP), val_loss=val)
    assert res.stop_reason == "max_epochs" and res.epochs == 20
    assert res.best_epoch == 1, "an equal validation loss is neither a new best nor a failure"


@pytest.mark.parametrize(
    ("options", "reason"),
    [
        (ScgOptions(goal=math.inf), "goal"),
        (ScgOptions(goal=-math.inf, min_grad=1e9), "min_grad"),
        (ScgOptions(goal=-math.inf, time_s=0.0), "time"),
        (ScgOptions(goal=-math.inf, epochs=0), "max_epochs"),
    ],
)
def test_each_stopping_rule_stops_before_any_epoch(options: ScgOptions, reason: str) -> None:
    res = scg(quadratic(), np.zeros(30), options)
    assert res.stop_reason == reason and res.epochs == 0 and res.history == []


def test_goal_stops_once_the_loss_reaches_it() -> None:
    q = quadratic()
    w_star = np.linalg.solve(q.A, q.b)
    goal = q.loss(w_star) + 1e-3
    res = scg(q, np.zeros(30), ScgOptions(goal=goal, min_grad=0.0))
    assert res.stop_reason == "goal" and res.loss <= goal
    assert res.history[-2].loss > goal, "it should stop at the first epoch that meets the goal"


def test_a_rejected_step_counts_as_an_epoch_and_raises_lambda() -> None:
    res = scg(LogCosh(), np.full(3, 6.0), ScgOptions(epochs=40, **NO_STOP))
    first = res.history[0]
    assert not first.accepted, "the quadratic model overshoots on the flat tail of log cosh"
    assert res.history[1].lam > first.lam or first.lam > ScgOptions().lambda_
    assert res.epochs == 40
    assert res.loss < LogCosh().loss(np.full(3, 6.0)) * 1e-3, "it should still converge"


def test_scg_is_deterministic() -> None:
    a = scg(quadratic(), np.zeros(30), ScgOptions(epochs=15, **NO_STOP))
    b = scg(quadratic(), np.zeros(30), ScgOptions(epochs=15, **NO_STOP))
    np.testing.assert_array_equal(a.w, b.w)
    assert [h.loss for h in a.history] == [h.loss for h in b.history]
