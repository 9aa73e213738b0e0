"""The actuator subcommands print one JSON object with the keys the issue names."""

from __future__ import annotations

import json

import pytest

from services.cli import main


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main(list(argv)) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, "--json prints exactly one line"
    result: dict = json.loads(out[0])
    return result


def test_collect_writes_the_dataset_and_its_metadata(capsys, tmp_path) -> None:
    out = tmp_path / "d.npz"
    meta = run_json(
        capsys, "collect", "--samples", "2000", "--seed", "1", "--out", str(out), "--json", "--quiet"
    )
    assert out.is_file() and out.with_suffix(".json").is_file()
    assert meta["samples"] == 2000 and meta["seed"] == 1
    assert set(meta["split"]) == {"train", "val", "test"}


def test_eval_ffmap_prints_the_held_out_metrics(capsys) -> None:
    r = run_json(capsys, "eval", "ffmap", "--samples", "4000", "--seed", "1", "--json")
    assert [w["wheel"] for w in r["wheels"]] == [0, 1, 2, 3]
    keys = {"test_mse", "test_mae", "test_rmse", "test_r2", "p95_abs_error"}
    assert all(keys <= set(w) for w in r["wheels"]) and keys <= set(r["mean"])


def test_bench_tracking_prints_every_controller(capsys) -> None:
    r = run_json(
        capsys,
        "bench",
        "tracking",
        "--terrain",
        "asphalt",
        "--seconds",
        "10",
        "--pi",
        "1,3",
        "--no-plots",
        "--json",
    )
    assert set(r["controllers"]) == {"ff_only", "fb_only", "ff_fb", "pi"}
    assert {"side_rmse_mps", "steady_state_error_mps", "step"} <= set(r["controllers"]["ff_fb"])


def test_bench_scg_reports_the_epoch_against_the_probe(capsys) -> None:
    pytest.importorskip("torch")
    r = run_json(capsys, "bench", "scg", "--samples", "3000", "--epochs", "2", "--probe-s", "0.2", "--json")
    assert r["samples"] == 3000 and r["epoch_s_median"] > 0 and r["matmul_probe_gflops"] > 0
    assert r["ratio_to_probe_bound"] > 0
