"""The actuator core: body command -> four wheel commands, u_i = u_FF,i(v_d,i) + u_f,i (paper section 3).

Pure: no bus, no clock, no files. The node (:mod:`services.actuator.node`), the tracking bench and the tests
drive it the same way: ``set_command`` whenever a supervisor command arrives, ``step`` once per wheel-state
tick (100 Hz).

- Body to wheels: v_L = v - omega B / 2, v_R = v + omega B / 2 with the nominal track B (the controller does
  not know the robot's ICR expansion); wheels 0 and 2 are left, 1 and 3 right.
- Feedforward: the frozen map of each wheel at its desired rim speed, recomputed only when the command
  changes (it depends on v_d alone). The maps were fitted where the wheel turns, |v| >= v_s (0.01 m/s);
  below that u_FF tapers linearly from f(+-v_s) to 0 at rest, so a robot told to stand still gets neutral
  commands instead of whatever the network interpolates across the deadband (decision, see the README).
- Feedback: the RAC law of :mod:`services.actuator.rac` on e = v_filt - v_d, where v_filt is the measured
  rim speed through a first-order low-pass (the paper filters the hydraulic-motor speed, section 4.1).
- Before the first command: v_d = 0 and no barrier term (E, O unknown), i.e. hold still.
- The command is clipped to the admissible [-1, 1].

``mode`` selects the controllers of the paper's table 12: ``ff_fb`` (the paper's), ``ff_only``, ``fb_only``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from services.actuator.ffmap import FeedforwardMap
from services.actuator.rac import Rac
from shared.geometry import body_to_sides
from shared.messages import N_WHEELS
from shared.params import Params

Array = npt.NDArray[np.float64]
Mode = Literal["ff_fb", "ff_only", "fb_only"]
MODES: tuple[Mode, ...] = ("ff_fb", "ff_only", "fb_only")
FF_CACHE_SIZE = 8192  # distinct (v, omega) commands kept; a field run sees about 1,300


class ActuatorError(ValueError):
    """A core that cannot be built or driven as asked (missing maps, wrong number of speeds)."""


@dataclass(frozen=True)
class ActuatorOutput:
    """One tick's commands and the law's internals (the wheel command's telemetry)."""

    u: Array
    v_d: Array
    e: Array
    u_ff: Array
    u_fb: Array
    chi_hat: Array
    barrier_saturated: bool


class ActuatorTick(NamedTuple):
    """:class:`ActuatorOutput` as plain floats, what :meth:`ActuatorCore.tick` returns: the node puts them
    in a message as they are."""

    u: list[float]
    v_d: list[float]
    e: list[float]
    u_ff: list[float]
    u_fb: list[float]
    chi_hat: list[float]
    barrier_saturated: bool


def wheel_references(v_mps: float, omega_radps: float, track_m: float) -> Array:
    left, right = body_to_sides(v_mps, omega_radps, track_m)
    return np.array([left, right, left, right])


class ActuatorCore:
    """Feedforward + RAC for the four wheels."""

    def __init__(
        self,
        params: Params,
        maps: Sequence[FeedforwardMap] | None,
        mode: Mode = "ff_fb",
        standstill_mps: float | None = None,
    ) -> None:
        if mode not in MODES:
            raise ActuatorError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")
        if mode != "fb_only" and (maps is None or len(maps) != N_WHEELS):
            raise ActuatorError(f"mode {mode} needs {N_WHEELS} feedforward maps")
        self.params = params
        self.maps = list(maps) if maps is not None else None
        self.mode = mode
        self.track_m = params.vehicle.track_m
        self.dt_s = 1.0 / params.rac.rate_hz
        tau = params.rac.speed_filter_tau_s
        self._filter_a = 1.0 if tau <= 0 else 1.0 - math.exp(-self.dt_s / tau)
        self.v_s = params.collection.standstill_mps if standstill_mps is None else standstill_mps
        self.rac = Rac(params.rac, N_WHEELS)
        self.reset()

    def reset(self) -> None:
        self.rac.reset()
        self.v_d = np.zeros(N_WHEELS)
        self.u_ff = self._feedforward(self.v_d)
        # The same as floats, for tick (the law runs on plain floats: see Rac).
        self._v_d = self.v_d.tolist()
        self._u_ff = self.u_ff.tolist()
        self.E_m: float | None = None
        self.O_m: float | None = None
        self.v_filt: list[float] | None = None
        self._command: tuple[float, float] | None = None
        # u_FF by exact (v, omega): the planner's references move on a lattice (accelerations from a grid
        # times dt), so about two thirds of the changed commands of a field run were seen before
        # (measured on the asphalt sequence), and one evaluation of the four maps is the costliest step on
        # the lockstep critical path. Exact keys: a hit returns what evaluating would.
        self._ff_cache: dict[tuple[float, float], Array] = {}
        self.ff_evaluations = 0

    def _feedforward(self, v_d: Array) -> Array:
        if self.maps is None or self.mode == "fb_only":
            return np.zeros(N_WHEELS)
        out = np.empty(N_WHEELS)
        for i, (fmap, v) in enumerate(zip(self.maps, v_d, strict=True)):
            if abs(v) >= self.v_s or self.v_s <= 0:
                out[i] = fmap.scalar(float(v))
            else:
                edge = fmap.scalar(math.copysign(self.v_s, v)) if v != 0 else 0.0
                out[i] = edge * abs(v) / self.v_s
        return out

    def set_command(self, v_mps: float, omega_radps: float, E_m: float, O_m: float) -> None:
        """A new body command with its safety circle; u_FF is recomputed only if (v, omega) changed."""
        key = (float(v_mps), float(omega_radps))
        if key != self._command:
            self._command = key
            self.v_d = wheel_references(key[0], key[1], self.track_m)
            cached = self._ff_cache.get(key)
            if cached is None:
                cached = self._feedforward(self.v_d)
                cached.setflags(write=False)
                if len(self._ff_cache) >= FF_CACHE_SIZE:
                    self._ff_cache.clear()
                self._ff_cache[key] = cached
                self.ff_evaluations += 1
            self.u_ff = cached
            self._v_d = self.v_d.tolist()
            self._u_ff = cached.tolist()
        self.E_m, self.O_m = float(E_m), float(O_m)

    def hold(self) -> None:
        """Hold still with no barrier term, as before the first command."""
        self.set_command(0.0, 0.0, 0.0, 1.0)
        self.E_m, self.O_m = None, None

    def step(self, measured_mps: Sequence[float] | Array) -> ActuatorOutput:
        """One control tick on the measured rim speeds; returns the commands and the law's internals."""
        t = self.tick(measured_mps)
        return ActuatorOutput(
            u=np.array(t.u),
            v_d=np.array(t.v_d),
            e=np.array(t.e),
            u_ff=np.array(t.u_ff),
            u_fb=np.array(t.u_fb),
            chi_hat=np.array(t.chi_hat),
            barrier_saturated=t.barrier_saturated,
        )

    def tick(self, measured_mps: Sequence[float] | Array) -> ActuatorTick:
        """:meth:`step` with its results as lists of floats.

        The law runs on plain floats, as :class:`Rac` does, elementwise in the order the array form had, so
        the results are the same bits: at four wheels and 100 Hz, numpy's per-call overhead cost more than
        the arithmetic.
        """
        meas = np.asarray(measured_mps, dtype=np.float64)
        if meas.shape != (N_WHEELS,):
            raise ActuatorError(f"expected {N_WHEELS} wheel speeds, got shape {meas.shape}")
        m = meas.tolist()
        if self.v_filt is None:
            v_filt = m
        else:
            a = self._filter_a
            v_filt = [f + a * (x - f) for f, x in zip(self.v_filt, m, strict=True)]
        self.v_filt = v_filt
        e = [f - d for f, d in zip(v_filt, self._v_d, strict=True)]
        u_fb, chi_hat, b = self.rac.step_floats(e, self.E_m, self.O_m, self.dt_s)
        u_ff = self._u_ff if self.mode != "fb_only" else [0.0] * N_WHEELS
        if self.mode == "ff_only":
            u_fb = [0.0] * N_WHEELS
        u = [min(max(f + g, -1.0), 1.0) for f, g in zip(u_ff, u_fb, strict=True)]
        return ActuatorTick(u, list(self._v_d), e, list(u_ff), u_fb, chi_hat, b.saturated)
