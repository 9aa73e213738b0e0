"""Held-out evaluation of feedforward maps on a freshly collected dataset (paper table 5's test rows).

``goalreach eval ffmap --samples N --seed S`` collects a new dataset with that seed (same envelope, same
cleaning, same split) and scores the maps on its test split. With the training dataset's seed and size it
reproduces the recorded test metrics exactly; with another seed it is a fresh held-out check. numpy only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from services.actuator.collect import collect
from services.actuator.ffmap import ARTIFACTS, METADATA_FILE, load_maps, regression_metrics
from shared.params import Params

EVAL_CHECK_SAMPLES = 20_000
EVAL_CHECK_SEED = 1
METRIC_KEYS = ("test_mse", "test_mae", "test_rmse", "test_r2", "p95_abs_error")


def evaluate_maps(samples: int, seed: int, params: Params, maps_dir: Path | None = None) -> dict[str, Any]:
    """Metrics of the maps in ``maps_dir`` on the test split of a new dataset."""
    data = collect(samples, seed, params, progress=False)
    maps = load_maps(maps_dir or ARTIFACTS)
    rows = []
    for i, fmap in enumerate(maps):
        v, u = data.pairs(i, "test")
        m = regression_metrics(u, fmap(v))
        rows.append(
            {
                "wheel": i,
                "test_samples": len(v),
                "test_mse": m["mse"],
                "test_mae": m["mae"],
                "test_rmse": m["rmse"],
                "test_r2": m["r2"],
                "p95_abs_error": m["p95_abs_error"],
            }
        )
    mean = {k: float(np.mean([r[k] for r in rows])) for k in METRIC_KEYS}
    return {"samples": data.meta["samples"], "seed": seed, "wheels": rows, "mean": mean}


def record_eval_check(out_dir: Path, params: Params) -> dict[str, Any]:
    """Store a small held-out evaluation in the maps' metadata, for the artifact test to reproduce."""
    check = evaluate_maps(EVAL_CHECK_SAMPLES, EVAL_CHECK_SEED, params, out_dir)
    path = Path(out_dir) / METADATA_FILE
    meta = json.loads(path.read_text())
    meta["eval_check"] = check
    path.write_text(json.dumps(meta, indent=2) + "\n")
    return check
