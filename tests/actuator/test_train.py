"""Training of feedforward maps with SCG on a tiny network: gradients, determinism, files, metadata."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from services.actuator.collect import collect  # noqa: E402
from services.actuator.ffmap import MapMinMax, load_maps, load_metadata  # noqa: E402
from services.actuator.scg import ScgOptions  # noqa: E402
from services.actuator.train_ffmap import MlpObjective, fit_wheel, nguyen_widrow, train_all  # noqa: E402
from shared.params import load_params  # noqa: E402

PARAMS = load_params("paper")
# Short recordings, so that a small dataset still has several robots per terrain in every subset.
SHORT = PARAMS.model_copy(update={"collection": PARAMS.collection.model_copy(update={"segment_s": 5.0})})
TINY = PARAMS.dnn.model_copy(update={"hidden_sizes": (12, 8, 6)})


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "d.npz"
    collect(6_000, seed=2, params=SHORT, progress=False).save(path)
    return path


def test_hand_written_gradient_matches_autograd() -> None:
    rng = np.random.default_rng(0)
    hidden = (7, 5, 3)
    x, t = rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500)
    obj = MlpObjective(x, t, MapMinMax(-0.05, 0.1), hidden, chunk_rows=170)
    w = nguyen_widrow(rng, hidden)
    loss, grad = obj.loss_grad(w)
    wt = torch.tensor(w, requires_grad=True)
    sizes, at, a = [1, *hidden, 1], 0, torch.tensor(x).reshape(-1, 1)
    for j in range(4):
        n_in, n_out = sizes[j], sizes[j + 1]
        W = wt[at : at + n_in * n_out].reshape(n_out, n_in)
        at += n_in * n_out
        b = wt[at : at + n_out]
        at += n_out
        a = a @ W.T + b
        a = torch.tanh(a) if j < 3 else a
    ref = obj.scale2 * ((a[:, 0] - torch.tensor(t)) ** 2).mean()
    ref.backward()
    assert loss == pytest.approx(float(ref.detach()), rel=1e-12)
    np.testing.assert_allclose(grad, wt.grad.numpy(), rtol=1e-10, atol=1e-14)
    assert obj.loss(w) == pytest.approx(loss, rel=1e-12)


def test_nguyen_widrow_spreads_the_first_layer_over_the_input_range() -> None:
    w = nguyen_widrow(np.random.default_rng(0), (320, 210, 105))
    W1, b1 = w[:320], w[320:640]
    assert np.allclose(np.abs(W1), 0.7 * 320)
    centres = np.sort(-b1 / W1)
    np.testing.assert_allclose(centres, np.linspace(-1, 1, 320), atol=1e-12)


def test_fit_wheel_is_deterministic_and_early_stops_on_validation(dataset_path) -> None:
    from services.actuator.collect import Dataset

    data = Dataset.load(dataset_path)
    opt = ScgOptions(epochs=25, goal=PARAMS.dnn.goal, min_grad=PARAMS.dnn.min_grad)
    a = fit_wheel(data, 1, TINY, seed=4, options=opt, progress=False)
    b = fit_wheel(data, 1, TINY, seed=4, options=opt, progress=False)
    np.testing.assert_array_equal(a.map.flat, b.map.flat)
    history = a.metrics["history"]
    assert history[-1]["train_mse"] < 0.2 * history[0]["train_mse"]
    k = a.metrics["best_epoch"]
    assert k > 0, "training should improve on the initial weights"
    best = min(h["val_mse"] for h in history)
    assert history[k - 1]["val_mse"] == best
    assert a.metrics["val_mse_unclipped"] == pytest.approx(best, rel=1e-9), (
        "the returned map is the best-validation one"
    )
    assert a.metrics["epochs"] <= 25 and a.metrics["stop_reason"] in ("max_epochs", "max_fail", "goal")


def test_fit_wheel_resumes_from_its_checkpoint(dataset_path, tmp_path) -> None:
    from services.actuator.collect import Dataset

    data = Dataset.load(dataset_path)
    ckpt = tmp_path / "ffmap_w1.npz"

    def fit(epochs: int, resume: bool):
        opt = ScgOptions(epochs=epochs, goal=0.0, min_grad=0.0)
        return fit_wheel(data, 1, TINY, seed=4, options=opt, progress=False, checkpoint=ckpt, resume=resume)

    first = fit(4, resume=False)
    note = json.loads(ckpt.with_suffix(".json").read_text())
    assert note["complete"] is False and note["checkpoint_epoch"] == first.metrics["best_epoch"]
    again = fit(10, resume=True)
    assert again.metrics["resumed_from_epoch"] == note["checkpoint_epoch"]
    assert note["checkpoint_epoch"] < again.metrics["epochs"] <= 10, "the epoch budget counts from 0"
    assert again.metrics["val_mse_unclipped"] <= note["val_mse"] * (1 + 1e-12)
    assert again.metrics["train_mse"] < first.metrics["train_mse"], "training went on from the checkpoint"


def test_train_all_writes_maps_and_metadata(dataset_path, tmp_path) -> None:
    opt = ScgOptions(epochs=3, goal=PARAMS.dnn.goal, min_grad=PARAMS.dnn.min_grad)
    summary = train_all(
        dataset_path, TINY, out_dir=tmp_path, seed=0, options=opt, progress=False, command="x"
    )
    assert len(load_maps(tmp_path)) == 4
    meta = load_metadata(tmp_path)
    assert meta == json.loads(json.dumps(summary))
    assert [w["wheel"] for w in meta["wheels"]] == [0, 1, 2, 3] and meta["regenerate"] == "x"
    assert set(meta["mean"]) >= {"test_r2", "train_mse", "best_epoch"}
