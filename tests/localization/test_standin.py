"""The pose stand-in: error model, low-pass filter, every pose fault, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.localization.core import PoseStandin
from shared.faults import ActiveFault
from shared.messages import Fault, TrackingState
from shared.params import LocalizationParams

P = LocalizationParams()


def active(kind: str, magnitude: float | None = None) -> ActiveFault:
    return ActiveFault(Fault(stamp_s=0.0, fault_id=kind, kind=kind, magnitude=magnitude), 0.0)


def run(standin: PoseStandin, n: int, faults=(), v: float = 0.2, t0: float = 0.0):
    out = []
    for k in range(n):
        t = t0 + k * 0.05
        out.append(standin.process(t, v * t, 0.0, 0.0, list(faults)))
    return out


def test_noise_and_lag_are_small_and_seeded() -> None:
    a = run(PoseStandin(P, 1), 400)
    b = run(PoseStandin(P, 1), 400)
    c = run(PoseStandin(P, 2), 400)
    assert a == b and a != c
    err = np.array([e.x_m - 0.2 * 0.05 * k for k, e in enumerate(a)])[50:]
    # the low-pass filter lags by about tau * v; the noise stays at the millimetre level
    assert abs(err.mean() + P.lowpass_tau_s * 0.2) < 0.005
    assert err.std() < 0.004
    assert all(e.valid and e.tracking == TrackingState.OK for e in a)


def test_pose_jump_offsets_by_the_magnitude() -> None:
    s = PoseStandin(P, 3)
    before = run(s, 20)[-1]
    jumped = s.process(1.0, 0.2, 0.0, 0.0, [active("pose_jump", 0.5)])
    assert math.hypot(jumped.x_m - before.x_m, jumped.y_m - before.y_m) == pytest.approx(0.5, abs=0.03)


def test_heading_jump_freeze_noise_delay_and_dropout() -> None:
    s = PoseStandin(P, 4)
    base = run(s, 40)
    h = s.process(2.0, 0.4, 0.0, 0.0, [active("heading_jump")])
    assert h.theta_rad == pytest.approx(base[-1].theta_rad + 0.3, abs=0.01)
    f1 = s.process(2.05, 0.41, 0.0, 0.0, [active("pose_freeze")])
    f2 = s.process(2.10, 0.42, 0.0, 0.0, [active("pose_freeze")])
    assert f1 == f2
    noisy = [s.process(2.15 + 0.05 * k, 0.0, 0.0, 0.0, [active("pose_noise", 0.2)]) for k in range(200)]
    assert np.std([n.y_m for n in noisy]) > 0.1
    s2 = PoseStandin(P, 5)
    run(s2, 40)
    delayed = s2.process(2.0, 0.4, 0.0, 0.0, [active("pose_delay", 0.5)])
    assert delayed.x_m == pytest.approx(0.2 * 1.5, abs=0.02), "the pose of 0.5 s ago"
    lost = s2.process(2.05, 0.41, 0.0, 0.0, [active("pose_dropout")])
    assert not lost.valid and lost.tracking == TrackingState.LOST
    back = s2.process(2.10, 0.42, 0.0, 0.0, [])
    assert back.valid and back.tracking == TrackingState.RECENTLY_LOST and back.resets == 1
    assert back.x_m == pytest.approx(0.42, abs=0.01), "the filter restarts from the new measurement"
