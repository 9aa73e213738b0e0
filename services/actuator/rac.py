"""The robust adaptive feedback law of the paper's section 3.2 (equations for u_i and chi_hat_i).

Per wheel i, with the tracking error e_i = v_i - v_d,i:

    u_i            = u_FF,i(v_d,i) - eps e_i / 2 - gamma e_i log^2(O / (O - E)) chi_hat_i
    d chi_hat_i/dt = -delta chi_hat_i / 2 + gamma e_i^2 log^2(O / (O - E)),   chi_hat_i(0) > 0

with eps = 1, gamma = 0.01, delta = 0.2 (paper section 4.2). E is the robot's distance from the centre of the
safety circle and O its radius; both come with the supervisor's command. The law is the same for the four
wheels; the Lyapunov argument of section 3.4 gives uniform ultimate boundedness of e_i and chi_hat_i.

Discretization at the control rate (100 Hz): the adaptive law is linear in chi_hat with a forcing term held
over the tick, so it is integrated exactly for that zero-order hold,
chi[k+1] = a chi[k] + (1 - a) (2 / delta) gamma e^2 B, a = exp(-delta dt / 2), which keeps chi_hat > 0 for
any step. The feedback of tick k uses chi_hat[k] (the value before the update), as the continuous law does.

The barrier B = log^2(O / (O - E)) is singular at E = O. E/O is capped at ``barrier_ratio_max`` (0.999): at
or beyond it (and for E >= O) B is held at its cap and the result is flagged ``barrier_saturated``, so the
law never returns NaN or inf. The supervisor brakes well before that (E >= O - eps_s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.params import RacParams

Array = npt.NDArray[np.float64]


class RacError(ValueError):
    """An argument the law cannot use (wrong shape, non-finite error, non-positive O)."""


@dataclass(frozen=True)
class Barrier:
    value: float  # log^2(O / (O - E)), capped
    saturated: bool


def barrier(E_m: float, O_m: float, ratio_max: float) -> Barrier:
    """log^2(O / (O - E)) with E/O capped at ``ratio_max``; saturated when the cap bites."""
    if not (math.isfinite(E_m) and math.isfinite(O_m)) or O_m <= 0.0:
        # Out of contract (the message models forbid it); the safest finite answer is the cap.
        return Barrier(math.log(1.0 / (1.0 - ratio_max)) ** 2, True)
    ratio = max(E_m, 0.0) / O_m
    saturated = ratio >= ratio_max
    ratio = min(ratio, ratio_max)
    # log(O / (O - E)) = -log(1 - E/O), computed without forming O - E.
    return Barrier(math.log1p(-ratio) ** 2, saturated)


@dataclass(frozen=True)
class RacOutput:
    u_fb: Array  # feedback part, -eps e / 2 - gamma e B chi_hat
    chi_hat: Array  # chi_hat used for this tick's feedback
    barrier: float
    barrier_saturated: bool


class Rac:
    """State (chi_hat per wheel) and one step of the law."""

    def __init__(self, params: RacParams, n_wheels: int = 4) -> None:
        self.params = params
        self.n = n_wheels
        self.chi_hat = np.full(n_wheels, params.chi_hat0)

    def reset(self) -> None:
        self.chi_hat = np.full(self.n, self.params.chi_hat0)

    def step(self, e_mps: Array, E_m: float | None, O_m: float | None, dt_s: float) -> RacOutput:
        """Feedback for errors ``e_mps`` (v - v_d per wheel), then advance chi_hat by ``dt_s``.

        ``E_m``/``O_m`` None means no safety circle is known yet (no command received): the barrier term is
        then zero, and the law is the proportional part alone.
        """
        e = np.asarray(e_mps, dtype=np.float64)
        if e.shape != (self.n,):
            raise RacError(f"expected {self.n} tracking errors, got shape {e.shape}")
        if not np.all(np.isfinite(e)):
            raise RacError("tracking errors must be finite")
        if dt_s <= 0 or not math.isfinite(dt_s):
            raise RacError(f"time step must be positive and finite, got {dt_s}")
        p = self.params
        if E_m is None or O_m is None:
            b = Barrier(0.0, False)
        else:
            b = barrier(E_m, O_m, p.barrier_ratio_max)
        chi = self.chi_hat.copy()
        u_fb = -0.5 * p.epsilon * e - p.gamma * e * b.value * chi
        a = math.exp(-0.5 * p.delta * dt_s)
        forcing = p.gamma * e * e * b.value
        self.chi_hat = a * chi + (1.0 - a) * (2.0 / p.delta) * forcing
        return RacOutput(u_fb=u_fb, chi_hat=chi, barrier=b.value, barrier_saturated=b.saturated)
