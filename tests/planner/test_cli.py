"""The planner's subcommands: eval, train, bench and experiment, each printing one JSON object."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from services.planner.evaluate import METRIC_KEYS
from services.planner.policy import find_shipped_table, load_qtable
from shared.params import load_params

REPO = Path(__file__).resolve().parents[2]


def run_json(capsys, argv: list[str]) -> dict:
    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, "--json prints exactly one line"
    return json.loads(out[0])


def test_eval_planner_prints_the_required_keys_with_the_baseline() -> None:
    argv = [
        sys.executable,
        "-m",
        "services.cli",
        "eval",
        "planner",
        "--episodes",
        "50",
        "--seed",
        "1",
        "--json",
    ]
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120, check=True)
    result = json.loads(proc.stdout)
    assert set(METRIC_KEYS) <= set(result)
    assert set(METRIC_KEYS) <= set(result["baseline"]), "the baseline reports the same keys"
    assert 0.0 <= result["success_rate"] <= 1.0 and result["violations"] == 0
    assert result["meta"]["episodes"] == 50 and result["meta"]["mode"] == "FullExecution"
    assert result["meta"]["profile"] == "planner_governed", "the planner's default is the governed table"


def test_eval_modes_change_only_the_execution_logic(capsys) -> None:
    full = run_json(capsys, ["eval", "planner", "--episodes", "20", "--no-baseline", "--json"])
    q_only = run_json(
        capsys, ["eval", "planner", "--episodes", "20", "--mode", "QOnly", "--no-baseline", "--json"]
    )
    assert q_only["hysteresis_active_pct"] == 0.0 and q_only["zero_lock_active_pct"] == 0.0
    assert "baseline" not in full


def test_train_planner_writes_table_metadata_and_curve(tmp_path, capsys) -> None:
    out = tmp_path / "q.npz"
    argv = ["train", "planner", "--profile", "paper", "--episodes", "200", "--seed", "3", "--out", str(out)]
    argv += ["--eval-episodes", "10", "--plain-seconds", "0.3", "--json"]
    result = run_json(capsys, argv)
    assert out.is_file() and (tmp_path / "q.json").is_file()
    assert (tmp_path / "q_curve.csv").is_file() and (tmp_path / "q_curve.png").stat().st_size > 1000
    lines = (tmp_path / "q_curve.csv").read_text().splitlines()
    assert lines[0].startswith("episode,return,moving_average") and len(lines) == 201
    meta = json.loads((tmp_path / "q.json").read_text())
    assert meta["seed"] == 3 and meta["episodes"] == 200 and meta["profile"] == "paper"
    assert meta["evaluation"]["metrics"] == result["metrics"]
    assert result["episodes_per_s"] > 0 and result["plain_episodes_per_s"] > 0 and result["speedup"] > 1


def test_bench_planner_reports_both_rates_and_the_decision_latency(capsys) -> None:
    argv = ["bench", "planner", "--episodes", "300", "--plain-seconds", "0.3", "--decision-states", "300"]
    d = run_json(capsys, [*argv, "--json"])
    assert d["vectorized_episodes_per_s"] > 0 and d["plain_episodes_per_s"] > 0
    assert d["speedup"] > 1.0
    dec = d["decision"]
    assert dec["profile"] == "planner_governed" and dec["states"] == 300
    assert 0 < dec["scalar_median_ms"] < dec["array_batch_of_one_median_ms"], "the one-state path is faster"


def test_experiment_planner_small_run_has_all_three_tables(tmp_path, capsys) -> None:
    argv = [
        "experiment",
        "planner",
        "--profile",
        "paper",
        "--runs",
        "2",
        "--seeds",
        "1",
        "--episodes",
        "150",
        "--eval-episodes",
        "10",
    ]
    argv += ["--variants", "Full,NoZeroLock", "--out", str(tmp_path / "exp"), "--json"]
    d = run_json(capsys, argv)
    assert d["table2"]["runs"] == 2
    assert set(d["table2"]["stats"]["position_rmse_m"]) >= {
        "mean",
        "std",
        "variance",
        "ci95_low",
        "ci95_high",
    }
    assert set(d["table9"]["rows"]) == {"Full", "NoZeroLock"}
    assert set(d["table10"]["rows"]) == {"FullExecution", "QOnly", "QPlusHysteresisOnly", "QPlusZeroLockOnly"}
    assert d["table10"]["rows"]["QOnly"]["any_modified_pct"] == 0.0
    assert "### Table 9" in (tmp_path / "exp.md").read_text()
    assert json.loads((tmp_path / "exp.json").read_text())["table2"]["runs"] == 2


def test_experiment_planner_still_accepts_the_older_table_names(capsys) -> None:
    argv = ["experiment", "planner", "--profile", "paper", "--tables", "table8", "--eval-episodes", "5"]
    d = run_json(capsys, [*argv, "--json"])
    assert "table10" in d and "table8" not in d and "table2" not in d and "table9" not in d
    assert d["table10"]["eval_episodes"] == 5


@pytest.mark.slow
def test_shipped_paper_table_is_reproduced_by_its_recorded_command(tmp_path, capsys) -> None:
    params = load_params("paper")
    shipped = load_qtable(find_shipped_table(params), params)
    argv = shlex.split(shipped.meta["regenerate"])[1:]
    out = argv.index("--out") + 1
    argv[out] = str(tmp_path / "again.npz")
    argv += ["--eval-episodes", "10", "--plain-seconds", "0", "--json"]
    assert main(argv) == 0
    capsys.readouterr()
    again = load_qtable(tmp_path / "again.npz", params)
    np.testing.assert_array_equal(again.q, shipped.q)
