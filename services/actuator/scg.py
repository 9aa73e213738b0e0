"""Moller's scaled conjugate gradient exactly as MATLAB's ``trainscg`` runs it (paper table 4).

The algorithm is transcribed from ``shared/design/REFERENCES.md`` section 1: full batch, float64, curvature
along the search direction by a finite difference of gradients (sigma_k = sigma / |p|), the Levenberg-like
scale lambda raised and lowered by the comparison parameter Delta, a restart to steepest descent every N
accepted steps (N = number of weights), and MATLAB's stopping rules: performance goal, epoch limit, time
limit, minimum gradient, and validation early stopping (``max_fail`` consecutive epochs whose validation loss
rises above the best so far; ties change nothing). A rejected step still counts as an epoch. The weights of
the best validation loss are returned.

The optimizer is generic: it sees only an :class:`Objective` with ``loss(w)`` and ``loss_grad(w)`` on a
float64 numpy vector, so it is tested on quadratics and least squares and drives the network of
:mod:`services.actuator.train_ffmap`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

Vector = npt.NDArray[np.float64]


class Objective(Protocol):
    """The training loss E(w) and its gradient."""

    def loss(self, w: Vector) -> float: ...

    def loss_grad(self, w: Vector) -> tuple[float, Vector]: ...


@dataclass(frozen=True)
class ScgOptions:
    """trainscg's parameters; the defaults are the paper's table 4 and MATLAB's defaults."""

    epochs: int = 500
    goal: float = 1.0e-6
    min_grad: float = 1.0e-10
    max_fail: int = 6
    sigma: float = 5.0e-5
    lambda_: float = 5.0e-7
    time_s: float = math.inf


@dataclass
class EpochRecord:
    epoch: int  # iterations completed, 1-based
    loss: float  # training loss after this epoch
    val_loss: float | None
    grad_norm: float
    lam: float
    alpha: float
    comparison: float  # Delta
    accepted: bool
    seconds: float  # wall time of this epoch


@dataclass
class ScgResult:
    w: Vector  # best-validation weights (the final weights when there is no validation)
    w_final: Vector
    loss: float  # training loss of the final weights
    best_epoch: int  # iterations completed when the best validation loss was seen (0 = the start)
    best_val_loss: float | None
    epochs: int
    stop_reason: str
    history: list[EpochRecord] = field(default_factory=list)


def scg(
    objective: Objective,
    w0: Vector,
    options: ScgOptions | None = None,
    val_loss: Callable[[Vector], float] | None = None,
    on_epoch: Callable[[EpochRecord], None] | None = None,
    on_best: Callable[[Vector, int, float], None] | None = None,
) -> ScgResult:
    """Minimize ``objective`` from ``w0``; early-stop on ``val_loss`` when given.

    ``on_epoch`` sees every epoch's record; ``on_best(w, epoch, val_loss)`` every new best validation loss
    (a trainer uses it to checkpoint the weights it would return).
    """
    opt = options or ScgOptions()
    started = time.monotonic()
    w = np.array(w0, dtype=np.float64, copy=True)
    n_weights = w.size
    E, g = objective.loss_grad(w)
    p = -g
    success = True
    lam, lam_bar = opt.lambda_, 0.0
    delta = 0.0
    best_w = w.copy()
    best_val = val_loss(w) if val_loss is not None else math.inf
    best_epoch = 0
    fails = 0
    history: list[EpochRecord] = []
    k = 0
    while True:
        grad_norm = float(np.sqrt(g @ g))
        if E <= opt.goal:
            reason = "goal"
        elif k >= opt.epochs:
            reason = "max_epochs"
        elif time.monotonic() - started >= opt.time_s:
            reason = "time"
        elif grad_norm <= opt.min_grad:
            reason = "min_grad"
        elif val_loss is not None and fails >= opt.max_fail:
            reason = "max_fail"
        else:
            reason = ""
        if reason:
            break
        t_epoch = time.monotonic()
        p2 = float(p @ p)
        if success:
            # Curvature along p from a finite difference of gradients.
            sigma_k = opt.sigma / math.sqrt(p2)
            _, g_sigma = objective.loss_grad(w + sigma_k * p)
            s = (g_sigma - g) / sigma_k
            delta = float(p @ s)
        # delta carries over from the last accepted step when this one was rejected.
        delta = delta + (lam - lam_bar) * p2
        if delta <= 0:
            # Make the Hessian estimate positive definite.
            lam_bar = 2.0 * (lam - delta / p2)
            delta = -delta + lam * p2
            lam = lam_bar
        mu = float(-(p @ g))
        alpha = mu / delta
        w_new = w + alpha * p
        # The trial loss and gradient together: the gradient is needed as soon as the step is accepted,
        # which is almost always, and one forward pass serves both.
        E_new, g_new = objective.loss_grad(w_new)
        comparison = 2.0 * delta * (E - E_new) / (mu * mu)
        if comparison >= 0:
            g_old = g
            w, g, E = w_new, g_new, E_new
            lam_bar = 0.0
            success = True
            # Restart every N steps, counting steps from 1 as Moller does (k is 0-based here): counting from
            # 0 would throw away the first conjugate direction and cost a quadratic its n-step convergence.
            if (k + 1) % n_weights == 0:
                p = -g
            else:
                beta = (float(g @ g) - float(g @ g_old)) / mu
                p = -g + beta * p
            if comparison >= 0.75:
                lam = 0.25 * lam
        else:
            lam_bar = lam
            success = False
        p2_now = float(p @ p)
        if comparison < 0.25 and p2_now != 0:
            lam = lam + delta * (1.0 - comparison) / p2_now
        k += 1
        v = None
        if val_loss is not None:
            v = val_loss(w)
            if v < best_val:
                best_w, best_val, best_epoch, fails = w.copy(), v, k, 0
                if on_best is not None:
                    on_best(best_w, k, v)
            elif v > best_val:
                fails += 1
        record = EpochRecord(
            epoch=k,
            loss=E,
            val_loss=v,
            grad_norm=float(np.sqrt(g @ g)),
            lam=lam,
            alpha=alpha,
            comparison=comparison,
            accepted=comparison >= 0,
            seconds=time.monotonic() - t_epoch,
        )
        history.append(record)
        if on_epoch is not None:
            on_epoch(record)
    if val_loss is None:
        best_w, best_epoch = w.copy(), k
    return ScgResult(
        w=best_w,
        w_final=w,
        loss=E,
        best_epoch=best_epoch,
        best_val_loss=best_val if val_loss is not None else None,
        epochs=k,
        stop_reason=reason,
        history=history,
    )
