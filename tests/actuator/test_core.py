"""The actuator core: wheel references, feedforward caching and taper, modes, filtering, limits."""

from __future__ import annotations

import numpy as np
import pytest

from services.actuator.core import ActuatorCore, ActuatorError, wheel_references
from services.actuator.ffmap import FeedforwardMap, MapMinMax, n_weights
from shared.params import load_params

PARAMS = load_params("paper")
HIDDEN = (6, 5, 4)


def tiny_maps(seed: int = 0) -> list[FeedforwardMap]:
    rng = np.random.default_rng(seed)
    return [
        FeedforwardMap(
            rng.normal(0, 0.5, n_weights(HIDDEN)), HIDDEN, MapMinMax(-0.15, 0.5), MapMinMax(-0.04, 0.07)
        )
        for _ in range(4)
    ]


def test_body_command_becomes_nominal_side_speeds() -> None:
    B = PARAMS.vehicle.track_m
    for v, w in [(0.0, 0.0), (0.2, 0.0), (0.0, 0.15), (0.25, -0.1)]:
        ref = wheel_references(v, w, B)
        np.testing.assert_allclose(ref, [v - w * B / 2, v + w * B / 2, v - w * B / 2, v + w * B / 2])
        assert (ref[0] + ref[1]) / 2 == pytest.approx(v) and (ref[1] - ref[0]) / B == pytest.approx(w)


def test_feedforward_is_recomputed_only_when_the_command_changes() -> None:
    core = ActuatorCore(PARAMS, tiny_maps())
    core.set_command(0.2, 0.05, 1.0, 4.0)
    core.set_command(0.2, 0.05, 1.5, 4.0)  # only the safety circle moved
    for _ in range(10):
        core.step(np.zeros(4))
    assert core.ff_evaluations == 1
    core.set_command(0.21, 0.05, 1.5, 4.0)
    assert core.ff_evaluations == 2
    assert core.E_m == 1.5 and core.O_m == 4.0


def test_feedforward_is_the_map_of_each_wheel_at_its_reference() -> None:
    maps = tiny_maps()
    core = ActuatorCore(PARAMS, maps)
    core.set_command(0.2, 0.1, 1.0, 4.0)
    out = core.step(core.v_d.copy())
    expected = [maps[i].scalar(float(core.v_d[i])) for i in range(4)]
    np.testing.assert_allclose(out.u_ff, expected, rtol=1e-12)


def test_feedforward_tapers_to_neutral_at_standstill() -> None:
    maps = tiny_maps()
    core = ActuatorCore(PARAMS, maps)
    v_s = PARAMS.collection.standstill_mps
    core.set_command(0.0, 0.0, 1.0, 4.0)
    np.testing.assert_array_equal(core.u_ff, np.zeros(4))
    core.set_command(0.5 * v_s, 0.0, 1.0, 4.0)
    np.testing.assert_allclose(core.u_ff, [0.5 * m.scalar(v_s) for m in maps])
    core.set_command(-0.5 * v_s, 0.0, 1.0, 4.0)
    np.testing.assert_allclose(core.u_ff, [0.5 * m.scalar(-v_s) for m in maps])


def test_before_any_command_the_wheels_are_held_still_without_a_barrier() -> None:
    core = ActuatorCore(PARAMS, tiny_maps())
    meas = np.array([0.05, -0.02, 0.0, 0.01])
    out = core.step(meas)
    np.testing.assert_array_equal(out.v_d, np.zeros(4))
    np.testing.assert_array_equal(out.u_ff, np.zeros(4))
    np.testing.assert_allclose(out.u_fb, -0.5 * PARAMS.rac.epsilon * meas)
    assert not out.barrier_saturated


def test_modes_select_the_terms_of_table_12() -> None:
    maps = tiny_maps()
    outs = {}
    for mode in ("ff_fb", "ff_only", "fb_only"):
        core = ActuatorCore(PARAMS, maps if mode != "fb_only" else None, mode=mode)  # type: ignore[arg-type]
        core.set_command(0.2, 0.0, 2.0, 4.0)
        outs[mode] = core.step(np.full(4, 0.15))
    np.testing.assert_allclose(outs["ff_only"].u, np.clip(outs["ff_fb"].u_ff, -1, 1))
    np.testing.assert_allclose(outs["fb_only"].u, outs["ff_fb"].u_fb)
    np.testing.assert_allclose(outs["ff_fb"].u, np.clip(outs["ff_fb"].u_ff + outs["ff_fb"].u_fb, -1, 1))


def test_measured_speed_is_low_pass_filtered_before_the_feedback() -> None:
    core = ActuatorCore(PARAMS, tiny_maps())
    core.step(np.zeros(4))
    out = core.step(np.ones(4))
    a = 1 - np.exp(-0.01 / PARAMS.rac.speed_filter_tau_s)
    np.testing.assert_allclose(out.e, np.full(4, a))


def test_commands_are_clipped_to_the_admissible_range() -> None:
    core = ActuatorCore(PARAMS, tiny_maps())
    core.set_command(0.0, 0.0, 2.0, 4.0)
    out = core.step(np.array([10.0, -10.0, 10.0, -10.0]))
    assert np.all(np.abs(out.u) <= 1.0) and out.u[0] == -1.0 and out.u[1] == 1.0


def test_bad_construction_and_inputs_raise() -> None:
    with pytest.raises(ActuatorError, match="maps"):
        ActuatorCore(PARAMS, None)
    with pytest.raises(ActuatorError, match="mode"):
        ActuatorCore(PARAMS, tiny_maps(), mode="bang_bang")  # type: ignore[arg-type]
    with pytest.raises(ActuatorError, match="4 wheel speeds"):
        ActuatorCore(PARAMS, tiny_maps()).step(np.zeros(3))
