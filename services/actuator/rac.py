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


NO_BARRIER = Barrier(0.0, False)  # no safety circle known yet: the proportional part alone


@dataclass(frozen=True)
class RacOutput:
    u_fb: Array  # feedback part, -eps e / 2 - gamma e B chi_hat
    chi_hat: Array  # chi_hat used for this tick's feedback
    barrier: float
    barrier_saturated: bool


class Rac:
    """State (chi_hat per wheel) and one step of the law.

    The law runs on plain floats (:meth:`step_floats`): for four wheels a numpy array operation costs more
    in call overhead than its arithmetic, and the actuator answers 100 wheel states a second. The operations
    are the same, in the same order, as the vectorized form, so the results are the same bits.
    """

    def __init__(self, params: RacParams, n_wheels: int = 4) -> None:
        self.params = params
        self.n = n_wheels
        self._chi: list[float] = []
        self.reset()

    @property
    def chi_hat(self) -> Array:
        """chi_hat per wheel (a copy of the law's state)."""
        return np.array(self._chi)

    @chi_hat.setter
    def chi_hat(self, value: Array) -> None:
        self._chi = np.asarray(value, dtype=np.float64).tolist()

    def reset(self) -> None:
        self._chi = [float(self.params.chi_hat0)] * self.n

    def step(self, e_mps: Array, E_m: float | None, O_m: float | None, dt_s: float) -> RacOutput:
        """Feedback for errors ``e_mps`` (v - v_d per wheel), then advance chi_hat by ``dt_s``.

        ``E_m``/``O_m`` None means no safety circle is known yet (no command received): the barrier term is
        then zero, and the law is the proportional part alone.
        """
        e = np.asarray(e_mps, dtype=np.float64)
        if e.shape != (self.n,):
            raise RacError(f"expected {self.n} tracking errors, got shape {e.shape}")
        u_fb, chi, b = self.step_floats(e.tolist(), E_m, O_m, dt_s)
        return RacOutput(
            u_fb=np.array(u_fb), chi_hat=np.array(chi), barrier=b.value, barrier_saturated=b.saturated
        )

    def step_floats(
        self, e: list[float], E_m: float | None, O_m: float | None, dt_s: float
    ) -> tuple[list[float], list[float], Barrier]:
        """:meth:`step` on a list of ``n`` floats: ``(u_fb, chi_hat used, barrier)``."""
        if len(e) != self.n:
            raise RacError(f"expected {self.n} tracking errors, got {len(e)}")
        if not all(map(math.isfinite, e)):
            raise RacError("tracking errors must be finite")
        if dt_s <= 0 or not math.isfinite(dt_s):
            raise RacError(f"time step must be positive and finite, got {dt_s}")
        p = self.params
        b = NO_BARRIER if E_m is None or O_m is None else barrier(E_m, O_m, p.barrier_ratio_max)
        chi = self._chi
        B, gamma = b.value, p.gamma
        # Grouped as the vectorized law was: (-eps / 2) e - ((gamma e) B) chi_hat, and the exact zero-order
        # hold chi' = a chi + ((1 - a) (2 / delta)) ((gamma e) e) B.
        k_p = -0.5 * p.epsilon
        a = math.exp(-0.5 * p.delta * dt_s)
        k_chi = (1.0 - a) * (2.0 / p.delta)
        u_fb = [k_p * ei - gamma * ei * B * ci for ei, ci in zip(e, chi, strict=True)]
        self._chi = [a * ci + k_chi * (gamma * ei * ei * B) for ei, ci in zip(e, chi, strict=True)]
        return u_fb, chi, b
