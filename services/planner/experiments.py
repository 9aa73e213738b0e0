"""The planner's experiments: table 2 (repeated runs), table 9 (retrained variants), table 10 (execution
modes); the training-speed and decision-latency benchmark is :mod:`services.planner.bench`.

* Table 2: ``runs`` independent runs; run i trains with seed i and is scored on the evaluation set of seed
  ``eval_seed + i``. Reported per metric: mean, standard deviation (n - 1), variance and the 95% confidence
  interval of the mean (Student t).
* Table 9: every variant of :data:`variants.VARIANTS` retrained from scratch with the same budget for
  ``seeds`` training seeds, each scored with its own execution logic on the same fixed evaluation set
  (``eval_seed``); mean and standard deviation across seeds.
* Table 10: one frozen table (the shipped one by default) under the four execution modes on that fixed set,
  with the share of decision steps where hysteresis, zero-lock or either changed the raw greedy action.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.planner.evaluate import METRIC_KEYS, TASK_METRIC_KEYS, evaluate
from services.planner.policy import GreedyPolicy, load_policy
from services.planner.policy_side import PolicySide, ZeroLock, profile_side
from services.planner.trainer import train
from services.planner.variants import variant, variants_for
from shared.params import Params, PlannerParams, load_params

log = logging.getLogger(__name__)

# The experiments, named by the paper's table numbers (its captions' order).
TABLES = ("table2", "table9", "table10")
# Their names in the older count of this repository, still accepted by ``--tables``.
TABLE_ALIASES = {"table3": "table2", "table7": "table9", "table8": "table10"}


@dataclass(frozen=True)
class ExecutionMode:
    """A table 10 execution logic: which policy-side mechanisms act on the frozen table."""

    hysteresis: bool
    zero_lock: bool
    governors: bool  # the profile's governors (ours), where it has them

    def side(self, p: PlannerParams) -> PolicySide:
        return profile_side(
            p,
            hysteresis=self.hysteresis,
            zero_lock=ZeroLock.CLAMP if self.zero_lock else ZeroLock.OFF,
            stop_governor=self.governors,
            turn_governor=self.governors,
        )


EXECUTION_MODES: dict[str, ExecutionMode] = {
    "FullExecution": ExecutionMode(hysteresis=True, zero_lock=True, governors=True),
    "QOnly": ExecutionMode(hysteresis=False, zero_lock=False, governors=False),
    "QPlusHysteresisOnly": ExecutionMode(hysteresis=True, zero_lock=False, governors=False),
    "QPlusZeroLockOnly": ExecutionMode(hysteresis=False, zero_lock=True, governors=False),
    # ours, only for profiles with the governors
    "QPlusGovernorsOnly": ExecutionMode(hysteresis=False, zero_lock=False, governors=True),
    "FullWithoutGovernors": ExecutionMode(hysteresis=True, zero_lock=True, governors=False),
}
GOVERNOR_MODES = ("QPlusGovernorsOnly", "FullWithoutGovernors")


def modes_for(p: PlannerParams) -> list[str]:
    """The table 10 modes of a profile: the paper's four, plus the governor modes where it has governors."""
    has = p.stop_governor or p.turn_governor
    return [m for m in EXECUTION_MODES if has or m not in GOVERNOR_MODES]


TABLE_METRICS = TASK_METRIC_KEYS

# Student t quantiles t_{0.975, df} for small df; beyond 30 the normal quantile is within 2%.
_T975 = {
    1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
    11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093,
    20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064, 25: 2.060, 26: 2.056, 27: 2.052, 28: 2.048,
    29: 2.045, 30: 2.042,
}  # fmt: skip


def t975(df: int) -> float:
    return _T975.get(df, 1.96) if df > 0 else math.nan


def describe(values: list[float]) -> dict[str, float]:
    """Mean, standard deviation, variance and 95% confidence interval of the mean."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    n = len(x)
    if n == 0:
        return {
            "n": 0,
            "mean": math.nan,
            "std": math.nan,
            "variance": math.nan,
            "ci95_low": math.nan,
            "ci95_high": math.nan,
        }
    mean = float(x.mean())
    var = float(x.var(ddof=1)) if n > 1 else 0.0
    half = t975(n - 1) * math.sqrt(var / n) if n > 1 else 0.0
    return {
        "n": n,
        "mean": mean,
        "std": math.sqrt(var),
        "variance": var,
        "ci95_low": mean - half,
        "ci95_high": mean + half,
    }


@dataclass(frozen=True)
class RunSpec:
    profile: str
    variant: str
    seed: int
    episodes: int
    eval_episodes: int
    eval_seed: int
    n_envs: int


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Train one table and score it with its variant's execution logic (a process-pool task)."""
    params = load_params(spec.profile)
    var = variant(spec.variant)
    result = train(params, spec.episodes, spec.seed, n_envs=spec.n_envs, variant_name=spec.variant)
    # Score the table as it would be shipped (float32), so that numbers match a saved artifact.
    policy = GreedyPolicy(result.q.astype(np.float32), params.planner, var.execution_side(params.planner))
    metrics, _ = evaluate(policy, params.planner, spec.eval_episodes, spec.eval_seed)
    return {
        "variant": spec.variant,
        "seed": spec.seed,
        "eval_seed": spec.eval_seed,
        "train_wall_s": result.wall_s,
        "train_success_last_1000": result.success_rate(1000),
        "metrics": metrics,
    }


def _map(specs: list[RunSpec], jobs: int, progress: Callable[[str], None] | None) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    started = time.perf_counter()
    if jobs <= 1:
        for i, spec in enumerate(specs):
            out.append(run_one(spec))
            if progress:
                progress(
                    f"{i + 1}/{len(specs)} runs ({spec.variant}, seed {spec.seed}), "
                    f"{time.perf_counter() - started:.0f} s"
                )
        return out
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for i, res in enumerate(pool.map(run_one, specs)):
            out.append(res)
            if progress:
                progress(f"{i + 1}/{len(specs)} runs {time.perf_counter() - started:.0f} s")
    return out


def table2(
    profile: str, runs: int, episodes: int, eval_episodes: int, eval_seed: int, n_envs: int, jobs: int,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:  # fmt: skip
    specs = [RunSpec(profile, "Full", i, episodes, eval_episodes, eval_seed + i, n_envs) for i in range(runs)]
    results = _map(specs, jobs, progress)
    stats = {k: describe([r["metrics"][k] for r in results]) for k in METRIC_KEYS}
    return {
        "runs": runs,
        "episodes": episodes,
        "eval_episodes": eval_episodes,
        "stats": stats,
        "per_run": results,
    }


def table9(
    profile: str, seeds: int, episodes: int, eval_episodes: int, eval_seed: int, n_envs: int, jobs: int,
    variants: list[str] | None = None, progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:  # fmt: skip
    names = variants or variants_for(load_params(profile).planner)
    specs = [
        RunSpec(profile, v, s, episodes, eval_episodes, eval_seed, n_envs)
        for v in names
        for s in range(seeds)
    ]
    results = _map(specs, jobs, progress)
    rows = {}
    for name in names:
        mine = [r for r in results if r["variant"] == name]
        rows[name] = {
            k: {
                "mean": describe([r["metrics"][k] for r in mine])["mean"],
                "std": describe([r["metrics"][k] for r in mine])["std"],
            }
            for k in METRIC_KEYS
        }
    return {
        "seeds": seeds,
        "episodes": episodes,
        "eval_episodes": eval_episodes,
        "eval_seed": eval_seed,
        "rows": rows,
        "per_run": results,
    }


def table10(params: Params, policy: GreedyPolicy, eval_episodes: int, eval_seed: int) -> dict[str, Any]:
    rows = {}
    for mode in modes_for(params.planner):
        side = EXECUTION_MODES[mode].side(params.planner)
        metrics, stats = evaluate(policy.with_side(side), params.planner, eval_episodes, eval_seed)
        decisions = float(stats.decision_steps.sum())
        metrics["any_modified_pct"] = (
            100.0 * float(stats.modified_steps.sum()) / decisions if decisions else 0.0
        )
        rows[mode] = metrics
    return {"eval_episodes": eval_episodes, "eval_seed": eval_seed, "rows": rows}


def run_experiments(
    profile: str,
    *,
    runs: int = 30,
    seeds: int = 3,
    episodes: int | None = None,
    eval_episodes: int | None = None,
    eval_seed: int = 1,
    n_envs: int = 1024,
    jobs: int = 1,
    qtable: Path | None = None,
    tables: tuple[str, ...] = TABLES,
    variants: list[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    params = load_params(profile)
    episodes = params.planner.episodes if episodes is None else episodes
    eval_episodes = params.planner.eval_episodes if eval_episodes is None else eval_episodes
    started = time.perf_counter()
    out: dict[str, Any] = {
        "profile": params.name,
        "episodes": episodes,
        "eval_episodes": eval_episodes,
        "eval_seed": eval_seed,
    }
    if "table2" in tables:
        out["table2"] = table2(profile, runs, episodes, eval_episodes, eval_seed, n_envs, jobs, progress)
    if "table9" in tables:
        out["table9"] = table9(
            profile, seeds, episodes, eval_episodes, eval_seed, n_envs, jobs, variants, progress
        )
    if "table10" in tables:
        out["table10"] = table10(params, load_policy(params, qtable), eval_episodes, eval_seed)
    out["wall_s"] = time.perf_counter() - started
    return out


def default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


# --- markdown ----------------------------------------------------------------------------------------


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}g}"


def markdown(result: dict[str, Any]) -> str:
    parts = [
        f"Profile `{result['profile']}`, {result['episodes']} training episodes, "
        f"{result['eval_episodes']} evaluation episodes."
    ]
    if "table2" in result:
        t2 = result["table2"]
        lines = [
            f"\n### Table 2: {t2['runs']} independent runs",
            "",
            "| metric | mean +/- std | variance | 95% CI |",
            "|---|---|---|---|",
        ]
        for key, s in t2["stats"].items():
            lines.append(
                f"| {key} | {_fmt(s['mean'])} +/- {_fmt(s['std'])} | {_fmt(s['variance'])} "
                f"| [{_fmt(s['ci95_low'])}, {_fmt(s['ci95_high'])}] |"
            )
        parts.append("\n".join(lines))
    if "table9" in result:
        t9 = result["table9"]
        head = "| variant | " + " | ".join(TABLE_METRICS) + " |"
        lines = [
            f"\n### Table 9: variants retrained ({t9['seeds']} seeds each, mean +/- std)",
            "",
            head,
            "|---" * (len(TABLE_METRICS) + 1) + "|",
        ]
        for name, row in t9["rows"].items():
            cells = [f"{_fmt(row[k]['mean'])} +/- {_fmt(row[k]['std'], 2)}" for k in TABLE_METRICS]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    if "table10" in result:
        t10 = result["table10"]
        keys: tuple[str, ...] = (*TABLE_METRICS, "hysteresis_active_pct", "zero_lock_active_pct")
        if any(row.get("stop_governor_active_pct") or row.get("turn_governor_active_pct")
               for row in t10["rows"].values()):  # fmt: skip
            keys = (*keys, "stop_governor_active_pct", "turn_governor_active_pct")
        keys = (*keys, "any_modified_pct")
        lines = [
            f"\n### Table 10: one frozen table, {len(t10['rows'])} execution modes",
            "",
            "| mode | " + " | ".join(keys) + " |",
            "|---" * (len(keys) + 1) + "|",
        ]
        for mode, row in t10["rows"].items():
            lines.append(f"| {mode} | " + " | ".join(_fmt(row[k]) for k in keys) + " |")
        parts.append("\n".join(lines))
    return "\n".join(parts) + "\n"
