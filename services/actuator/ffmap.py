"""The frozen DNN feedforward map u_FF,i = f_beta_i*(v_d,i) of the paper's section 3.1, evaluated with numpy.

A map is MATLAB's ``feedforwardnet`` as table 4 configures it: one input, hidden layers of tanh (``tansig``)
units, a linear (``purelin``) output, and ``mapminmax`` on input and target, y = 2 (x - x_min) /
(x_max - x_min) - 1 with the training set's extremes, inverted on the output. Running services evaluate the
maps here, with numpy alone; torch is only used to train them (:mod:`services.actuator.train_ffmap`), and a
test checks the two forward passes agree to 1e-9 in float64.

Weights travel as one flat float64 vector, layer by layer, each layer's weight matrix (row-major, shape
(out, in)) followed by its bias: the same layout the trainer optimizes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.messages import N_WHEELS

Array = npt.NDArray[np.float64]
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
METADATA_FILE = "ffmap.json"


class FfmapError(ValueError):
    """A map file that is missing or does not match the expected layout."""


def layer_sizes(hidden_sizes: tuple[int, ...] | list[int]) -> list[int]:
    return [1, *hidden_sizes, 1]


def n_weights(hidden_sizes: tuple[int, ...] | list[int]) -> int:
    sizes = layer_sizes(hidden_sizes)
    return sum(sizes[j + 1] * sizes[j] + sizes[j + 1] for j in range(len(sizes) - 1))


def unpack(flat: Array, hidden_sizes: tuple[int, ...] | list[int]) -> list[tuple[Array, Array]]:
    """Split a flat weight vector into (W, b) per layer, W of shape (out, in)."""
    sizes = layer_sizes(hidden_sizes)
    if flat.shape != (n_weights(hidden_sizes),):
        raise FfmapError(f"expected {n_weights(hidden_sizes)} weights for {sizes}, got shape {flat.shape}")
    layers, at = [], 0
    for j in range(len(sizes) - 1):
        n_in, n_out = sizes[j], sizes[j + 1]
        W = flat[at : at + n_out * n_in].reshape(n_out, n_in)
        at += n_out * n_in
        b = flat[at : at + n_out]
        at += n_out
        layers.append((W, b))
    return layers


@dataclass(frozen=True)
class MapMinMax:
    """MATLAB's ``mapminmax`` to [-1, 1] with fixed extremes."""

    x_min: float
    x_max: float

    def apply(self, x: Array) -> Array:
        return 2.0 * (x - self.x_min) / (self.x_max - self.x_min) - 1.0

    def reverse(self, y: Array) -> Array:
        return (y + 1.0) * (0.5 * (self.x_max - self.x_min)) + self.x_min


@dataclass(frozen=True)
class FeedforwardMap:
    """One wheel's frozen map from desired rim speed (m/s) to nominal drive command."""

    flat: Array
    hidden_sizes: tuple[int, ...]
    input_map: MapMinMax
    target_map: MapMinMax

    def __post_init__(self) -> None:
        layers = unpack(self.flat, self.hidden_sizes)
        object.__setattr__(self, "_layers", layers)

    def normalized(self, x_n: Array) -> Array:
        """The network on normalized inputs (n,) -> normalized outputs (n,)."""
        layers: list[tuple[Array, Array]] = self._layers  # type: ignore[attr-defined]
        W1, b1 = layers[0]
        a = np.tanh(np.multiply.outer(x_n, W1[:, 0]) + b1)
        for W, b in layers[1:-1]:
            a = np.tanh(a @ W.T + b)
        W, b = layers[-1]
        out: Array = (a @ W.T + b)[:, 0]
        return out

    def raw(self, v_mps: Array) -> Array:
        """u = f(v) with no input clipping (what the training loss saw)."""
        v = np.asarray(v_mps, dtype=np.float64)
        return self.target_map.reverse(self.normalized(self.input_map.apply(v.reshape(-1)))).reshape(v.shape)

    def __call__(self, v_mps: Array | float) -> Array:
        """u_FF = f(v_d), with v_d clipped to the recorded envelope: outside it the map is not claimed to
        hold (paper section 4.2) and the network must not extrapolate; the residual is the RAC's job."""
        v = np.clip(np.asarray(v_mps, dtype=np.float64), self.input_map.x_min, self.input_map.x_max)
        return self.raw(v)

    def scalar(self, v_mps: float) -> float:
        return float(self(np.array([v_mps]))[0])

    # -- files -------------------------------------------------------------------------------------

    def save(self, path: Path) -> None:
        np.savez(
            path,
            flat=self.flat,
            hidden_sizes=np.array(self.hidden_sizes, dtype=np.int64),
            input_range=np.array([self.input_map.x_min, self.input_map.x_max]),
            target_range=np.array([self.target_map.x_min, self.target_map.x_max]),
        )

    @classmethod
    def load(cls, path: Path) -> FeedforwardMap:
        if not Path(path).is_file():
            raise FfmapError(f"no feedforward map at {path} (train one with `goalreach train ffmap`)")
        try:
            with np.load(path, allow_pickle=False) as z:
                hidden = tuple(int(h) for h in z["hidden_sizes"])
                lo, hi = (float(x) for x in z["input_range"])
                t_lo, t_hi = (float(x) for x in z["target_range"])
                return cls(
                    np.array(z["flat"], dtype=np.float64), hidden, MapMinMax(lo, hi), MapMinMax(t_lo, t_hi)
                )
        except (KeyError, ValueError, OSError) as exc:
            raise FfmapError(f"{path} is not a feedforward map: {exc}") from exc


def map_path(directory: Path, wheel: int) -> Path:
    return Path(directory) / f"ffmap_w{wheel}.npz"


def load_maps(directory: Path = ARTIFACTS) -> list[FeedforwardMap]:
    """The four wheels' maps from ``directory`` (the shipped artifacts by default)."""
    return [FeedforwardMap.load(map_path(directory, i)) for i in range(N_WHEELS)]


def load_metadata(directory: Path = ARTIFACTS) -> dict[str, Any]:
    path = Path(directory) / METADATA_FILE
    if not path.is_file():
        raise FfmapError(f"no map metadata at {path}")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def regression_metrics(u_true: Array, u_pred: Array) -> dict[str, float]:
    """Table 5's error measures of one map on one set (units of the drive command)."""
    err = u_pred - u_true
    sse = float(err @ err)
    sst = float(((u_true - u_true.mean()) ** 2).sum())
    mse = sse / len(err)
    return {
        "mse": mse,
        "mae": float(np.abs(err).mean()),
        "rmse": float(np.sqrt(mse)),
        "r2": 1.0 - sse / sst if sst > 0 else float("nan"),
        "p95_abs_error": float(np.percentile(np.abs(err), 95)),
    }
