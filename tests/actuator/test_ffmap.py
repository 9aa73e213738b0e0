"""The feedforward maps: numpy/torch parity, file round trip, and the shipped artifacts."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from services.actuator.evaluate import evaluate_maps
from services.actuator.ffmap import (
    ARTIFACTS,
    FeedforwardMap,
    FfmapError,
    MapMinMax,
    load_maps,
    load_metadata,
    n_weights,
    unpack,
)
from shared.params import load_params

PARAMS = load_params("paper")
HIDDEN = tuple(PARAMS.dnn.hidden_sizes)


def test_the_network_is_table_4s() -> None:
    assert HIDDEN == (320, 210, 105)
    assert n_weights(HIDDEN) == 320 * 2 + 210 * 321 + 105 * 211 + 106
    layers = unpack(np.zeros(n_weights(HIDDEN)), HIDDEN)
    assert [W.shape for W, _ in layers] == [(320, 1), (210, 320), (105, 210), (1, 105)]
    with pytest.raises(FfmapError, match="weights"):
        unpack(np.zeros(10), HIDDEN)


def test_mapminmax_maps_the_training_range_onto_minus_one_one_and_back() -> None:
    m = MapMinMax(-0.12, 0.48)
    x = np.array([-0.12, 0.18, 0.48, 1.0])
    np.testing.assert_allclose(m.apply(x)[:3], [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(m.reverse(m.apply(x)), x)


def test_numpy_forward_pass_matches_torch_to_1e_9() -> None:
    torch = pytest.importorskip("torch")
    from services.actuator.train_ffmap import MlpObjective, nguyen_widrow

    rng = np.random.default_rng(0)
    in_map, out_map = MapMinMax(-0.13, 0.49), MapMinMax(-0.045, 0.085)
    v = rng.uniform(-0.13, 0.49, 20_000)
    for w in (nguyen_widrow(rng, HIDDEN), rng.normal(0, 0.1, n_weights(HIDDEN))):
        fmap = FeedforwardMap(w, HIDDEN, in_map, out_map)
        objective = MlpObjective(in_map.apply(v), np.zeros_like(v), out_map, HIDDEN)
        with torch.no_grad():
            u_torch = out_map.reverse(objective.forward(w).numpy()[:, 0])
        assert np.abs(fmap.raw(v) - u_torch).max() <= 1e-9


def test_map_clips_its_input_to_the_recorded_envelope() -> None:
    rng = np.random.default_rng(1)
    fmap = FeedforwardMap(
        rng.normal(0, 0.1, n_weights((4, 3, 2))), (4, 3, 2), MapMinMax(-0.1, 0.4), MapMinMax(0, 1)
    )
    assert fmap.scalar(0.9) == fmap.scalar(0.4) and fmap.scalar(-3.0) == fmap.scalar(-0.1)


def test_map_file_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(2)
    fmap = FeedforwardMap(
        rng.normal(0, 0.1, n_weights((4, 3, 2))), (4, 3, 2), MapMinMax(-0.1, 0.4), MapMinMax(0, 1)
    )
    fmap.save(tmp_path / "m.npz")
    back = FeedforwardMap.load(tmp_path / "m.npz")
    v = np.linspace(-0.1, 0.4, 50)
    np.testing.assert_array_equal(back(v), fmap(v))
    with pytest.raises(FfmapError, match="no feedforward map"):
        FeedforwardMap.load(tmp_path / "none.npz")


def test_running_services_do_not_import_torch() -> None:
    code = (
        "import sys; import services.actuator.node, services.actuator.__main__, services.actuator.evaluate; "
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# -- the shipped artifacts -------------------------------------------------------------------------


def test_shipped_maps_load_with_their_metadata() -> None:
    maps = load_maps()
    meta = load_metadata()
    assert len(maps) == 4 and all(m.hidden_sizes == HIDDEN for m in maps)
    assert [w["wheel"] for w in meta["wheels"]] == [0, 1, 2, 3]
    for key in ("profile", "seed", "dataset", "regenerate", "training_s_total", "eval_check", "scg_options"):
        assert key in meta, f"metadata lacks {key}"
    assert all((ARTIFACTS / f"ffmap_w{i}.npz").stat().st_size < 1_000_000 for i in range(4))


def test_shipped_maps_meet_the_table_5_targets() -> None:
    for w in load_metadata()["wheels"]:
        assert w["test_r2"] >= 0.995, f"wheel {w['wheel']}: test R^2 {w['test_r2']}"
        mses = [w["train_mse"], w["val_mse"], w["test_mse"]]
        assert max(mses) <= 1.3 * min(mses), f"wheel {w['wheel']}: train/val/test MSE {mses}"


def test_shipped_maps_reproduce_their_recorded_held_out_check() -> None:
    check = load_metadata()["eval_check"]
    again = evaluate_maps(check["samples"], check["seed"], PARAMS)
    for got, want in zip(again["wheels"], check["wheels"], strict=True):
        for key in ("test_mse", "test_mae", "test_r2", "p95_abs_error"):
            assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-15), f"wheel {want['wheel']} {key}"
