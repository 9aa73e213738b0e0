"""The law runs on plain floats (services/actuator/core.py, rac.py): it must give the very bits the array form
of the paper's equations gave. The array form is written out here as the reference, as it stood before."""

from __future__ import annotations

import math

import numpy as np

from services.actuator.core import ActuatorCore, wheel_references
from services.actuator.ffmap import load_maps
from services.actuator.rac import Rac, barrier
from shared.params import load_params

PARAMS = load_params()


def array_rac_step(chi: np.ndarray, e: np.ndarray, E: float | None, O: float | None, dt: float):
    """The vectorized RAC step as it was: (u_fb, chi used, chi next, saturated)."""
    p = PARAMS.rac
    if E is None or O is None:
        value, saturated = 0.0, False
    else:
        b = barrier(E, O, p.barrier_ratio_max)
        value, saturated = b.value, b.saturated
    chi = chi.copy()
    u_fb = -0.5 * p.epsilon * e - p.gamma * e * value * chi
    a = math.exp(-0.5 * p.delta * dt)
    forcing = p.gamma * e * e * value
    return u_fb, chi, a * chi + (1.0 - a) * (2.0 / p.delta) * forcing, saturated


def test_rac_on_floats_gives_the_array_forms_bits() -> None:
    rng = np.random.default_rng(5)
    for case in range(2000):
        rac = Rac(PARAMS.rac)
        chi0 = rng.uniform(0.01, 5.0, 4)
        rac.chi_hat = chi0
        e = rng.normal(0.0, 0.3, 4)
        O = float(rng.uniform(0.5, 20.0))
        E = None if case % 7 == 0 else float(rng.uniform(0.0, 1.2 * O))
        dt = float(rng.choice([0.01, rng.uniform(1e-4, 1.0)]))
        u_fb, chi, chi_next, saturated = array_rac_step(chi0, e, E, O, dt)
        out = rac.step(e, E, O if E is not None else None, dt)
        assert out.u_fb.tolist() == u_fb.tolist(), f"case {case}: u_fb"
        assert out.chi_hat.tolist() == chi.tolist(), f"case {case}: chi_hat used"
        assert rac.chi_hat.tolist() == chi_next.tolist(), f"case {case}: chi_hat next"
        assert out.barrier_saturated == saturated, f"case {case}: saturation flag"


def test_core_on_floats_gives_the_array_forms_bits() -> None:
    """A thousand ticks of changing commands and noisy speeds, in every mode, against the array form."""
    maps = load_maps()
    for mode in ("ff_fb", "ff_only", "fb_only"):
        rng = np.random.default_rng(9)
        core = ActuatorCore(PARAMS, maps, mode=mode)
        p = PARAMS.rac
        tau = p.speed_filter_tau_s
        dt = 1.0 / p.rate_hz
        a_f = 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)
        chi = np.full(4, p.chi_hat0)
        v_filt = None
        E = O = None
        v_d = np.zeros(4)
        for k in range(1000):
            if k % 5 == 0 and k > 0:
                v, w = round(float(rng.uniform(-0.5, 0.8)), 2), round(float(rng.uniform(-0.1, 0.1)), 2)
                E, O = float(rng.uniform(0.0, 3.0)), 4.0
                core.set_command(v, w, E, O)
                v_d = wheel_references(v, w, core.track_m)
            meas = rng.normal(0.3, 0.2, 4)
            out = core.step(meas)
            v_filt = meas.copy() if v_filt is None else v_filt + a_f * (meas - v_filt)
            e = v_filt - v_d
            u_fb, chi_used, chi, _ = array_rac_step(chi, e, E, O, dt)
            u_ff = core.u_ff if mode != "fb_only" else np.zeros(4)
            u_fb = u_fb if mode != "ff_only" else np.zeros(4)
            u = np.clip(u_ff + u_fb, -1.0, 1.0)
            for name, got, want in (
                ("u", out.u, u),
                ("e", out.e, e),
                ("u_fb", out.u_fb, u_fb),
                ("u_ff", out.u_ff, u_ff),
                ("chi_hat", out.chi_hat, chi_used),
                ("v_d", out.v_d, v_d),
            ):
                assert got.tolist() == want.tolist(), f"{mode}, tick {k}: {name}"
