"""Planner subcommands: ``goalreach train|eval|bench|experiment planner``.

Long jobs log their progress on stderr; ``--json`` prints exactly one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
from pathlib import Path
from typing import Any

from services.cli import emit, markdown_table
from shared.exitcodes import BadInput

log = logging.getLogger("goalreach.planner")

MODES = (
    "FullExecution",
    "QOnly",
    "QPlusHysteresisOnly",
    "QPlusZeroLockOnly",
    "QPlusGovernorsOnly",
    "FullWithoutGovernors",
)
CURVE_WINDOW = 500
# A small evaluation recorded in the table's metadata, cheap enough for the test that checks the artifact.
CHECK_EPISODES = 100
CHECK_SEED = 1


def _default_profile() -> str:
    """The planner service's default (GOALREACH_PLANNER_PROFILE, GOALREACH_PROFILE, planner_governed)."""
    from services.planner.policy import planner_profile
    from shared.settings import Settings

    settings = Settings.from_env(os.environ)
    return planner_profile(settings.planner_profile, settings.profile)


def register(commands: Any, groups: dict[str, Any]) -> None:
    p = groups["train"].add_parser("planner", help="train the Q-learning planner (vectorized numpy)")
    p.add_argument("--profile", help="parameter profile (default: the planner service's, planner_governed)")
    p.add_argument("--episodes", type=int, help="training episodes (default: the profile's, 30000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="Q-table .npz (default: the shipped artifact of the profile)")
    p.add_argument("--n-envs", type=int, default=1024, help="environments stepped together")
    p.add_argument("--variant", default="Full", help="table 9 variant to train")
    p.add_argument(
        "--eval-episodes", type=int, help="greedy evaluation of the result (default: the profile's)"
    )
    p.add_argument("--eval-seed", type=int, default=1)
    p.add_argument(
        "--plain-seconds", type=float, default=10.0, help="time budget of the plain baseline (0: skip)"
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_train)

    p = groups["eval"].add_parser("planner", help="greedy evaluation of a frozen Q-table, with the baseline")
    p.add_argument("--profile")
    p.add_argument("--qtable", type=Path, help="table to evaluate (default: the shipped one of the profile)")
    p.add_argument("--episodes", type=int, help="evaluation episodes (default: the profile's, 1000)")
    p.add_argument("--seed", type=int, default=1, help="seed of the evaluation goal set")
    p.add_argument("--mode", choices=MODES, default="FullExecution", help="execution logic (table 10)")
    p.add_argument("--no-baseline", action="store_true", help="skip the classical baseline")
    p.add_argument("--plot", type=Path, help="write a PNG of a few trajectories here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_eval)

    p = groups["bench"].add_parser(
        "planner",
        help="vectorized training speed against the plain per-step loop, and the service's decision latency",
    )
    p.add_argument("--profile")
    p.add_argument("--episodes", type=int, help="training episodes (default: the profile's, 30000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=1024)
    p.add_argument("--plain-seconds", type=float, default=20.0, help="time budget of the plain per-step loop")
    p.add_argument(
        "--decision-states", type=int, default=20000, help="random states of the decision-latency measurement"
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)

    p = groups["experiment"].add_parser("planner", help="tables 2, 9 and 10 of the paper")
    p.add_argument("--profile")
    p.add_argument("--runs", type=int, default=30, help="table 2: independent runs")
    p.add_argument("--seeds", type=int, default=3, help="table 9: training seeds per variant")
    p.add_argument("--episodes", type=int, help="training episodes per run (default: the profile's)")
    p.add_argument("--eval-episodes", type=int, help="evaluation episodes per run (default: the profile's)")
    p.add_argument("--eval-seed", type=int, default=1)
    p.add_argument("--n-envs", type=int, default=1024)
    p.add_argument("--jobs", type=int, default=1, help="training runs in parallel processes")
    p.add_argument(
        "--tables",
        default="table2,table9,table10",
        help="comma-separated subset (the older names table3, table7, table8 still work)",
    )
    p.add_argument("--variants", help="table 9: comma-separated subset of the variants")
    p.add_argument("--qtable", type=Path, help="table 10: the frozen table (default: the shipped one)")
    p.add_argument("--out", type=Path, help="also write <out>.json and <out>.md")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_experiment)


def _progress(done: int, total: int, wall_s: float) -> None:
    rate = done / wall_s if wall_s > 0 else 0.0
    log.info("train planner: %d/%d episodes, %.1f s, %.0f episodes/s", done, total, wall_s, rate)


def _train(args: argparse.Namespace) -> int:
    from services.planner.evaluate import evaluate
    from services.planner.plots import plot_curve, write_curve_csv
    from services.planner.policy import GreedyPolicy, artifact_paths, load_qtable, save_qtable
    from services.planner.trainer import train, train_plain
    from services.planner.variants import variant
    from shared.params import load_params

    profile = args.profile or _default_profile()
    params = load_params(profile)
    episodes = args.episodes or params.planner.episodes
    eval_episodes = args.eval_episodes or params.planner.eval_episodes
    out = args.out or artifact_paths(profile)[0]
    log.info(
        "train planner: profile %s, %d episodes, seed %d, %d environments",
        params.name,
        episodes,
        args.seed,
        args.n_envs,
    )
    result = train(
        params, episodes, args.seed, n_envs=args.n_envs, variant_name=args.variant, progress=_progress
    )
    stem = Path(out).with_suffix("")
    curve_csv, curve_png = Path(f"{stem}_curve.csv"), Path(f"{stem}_curve.png")
    # Save first, then score the table as stored (float32), so the recorded metrics are the artifact's.
    save_qtable(Path(out), result.q, params, {})
    table = load_qtable(Path(out), params)
    policy = GreedyPolicy(table.q, params.planner, variant(args.variant).execution_side(params.planner))
    log.info("eval planner: %d episodes, seed %d", eval_episodes, args.eval_seed)
    metrics, _ = evaluate(policy, params.planner, eval_episodes, args.eval_seed)
    check, _ = evaluate(policy, params.planner, CHECK_EPISODES, CHECK_SEED)
    speed: dict[str, Any] = {
        "episodes_per_s": result.episodes_per_s,
        "env_steps": result.env_steps,
        "env_steps_per_s": result.env_steps / result.wall_s,
    }
    if args.plain_seconds > 0:
        plain = train_plain(
            params, episodes, args.seed, variant_name=args.variant, time_budget_s=args.plain_seconds
        )
        plain_rate = plain.env_steps / plain.wall_s
        speed.update(
            plain_episodes=plain.episodes,
            plain_wall_s=plain.wall_s,
            plain_episodes_per_s=plain.episodes_per_s,
            plain_env_steps_per_s=plain_rate,
            plain_projected_s=result.env_steps / plain_rate,
            speedup=result.env_steps / plain_rate / result.wall_s,
        )
    command = (
        f"goalreach train planner --profile {shlex.quote(profile)} --episodes {episodes} --seed {args.seed} "
        f"--n-envs {args.n_envs} --variant {args.variant} --out {shlex.quote(_display_path(Path(out)))}"
    )
    meta = {
        "variant": args.variant,
        "seed": args.seed,
        "episodes": episodes,
        "n_envs": args.n_envs,
        "train_wall_s": result.wall_s,
        "train_success_last_1000": result.success_rate(1000),
        "speed": speed,
        "evaluation": {
            "episodes": eval_episodes,
            "seed": args.eval_seed,
            "mode": "FullExecution",
            "metrics": metrics,
        },
        "check_evaluation": {"episodes": CHECK_EPISODES, "seed": CHECK_SEED, "metrics": check},
        "regenerate": command,
        "curve": {"csv": curve_csv.name, "png": curve_png.name, "window": CURVE_WINDOW},
    }
    save_qtable(Path(out), result.q, params, meta)
    write_curve_csv(curve_csv, result.returns, result.outcomes, CURVE_WINDOW)
    plot_curve(
        curve_png,
        result.returns,
        CURVE_WINDOW,
        f"Q-learning training, profile {params.name}, seed {args.seed}",
    )
    report = {
        "qtable": _display_path(Path(out)),
        "wall_s": result.wall_s,
        **speed,
        "metrics": metrics,
        "regenerate": command,
    }
    rows = [
        [
            "vectorized",
            result.episodes,
            round(result.wall_s, 2),
            result.episodes_per_s,
            result.env_steps / result.wall_s,
        ]
    ]
    if "plain_episodes" in speed:
        rows.append(
            [
                "plain per-step",
                speed["plain_episodes"],
                speed["plain_wall_s"],
                speed["plain_episodes_per_s"],
                speed["plain_env_steps_per_s"],
            ]
        )
    table_txt = markdown_table(["trainer", "episodes", "wall s", "episodes/s", "env steps/s"], rows)
    if "speedup" in speed:
        table_txt += f"\n\nspeed-up (same env steps): {speed['speedup']:.1f}x"
    table_txt += "\n\n" + _metrics_table({"planner": metrics})
    emit(report, args.json, table_txt)
    return 0


def _display_path(path: Path) -> str:
    """A path relative to the repository (the working directory) when it lies inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _metrics_table(rows: dict[str, dict[str, Any]]) -> str:
    from services.planner.evaluate import METRIC_KEYS

    return markdown_table(
        ["controller", *METRIC_KEYS], [[name, *(m.get(k) for k in METRIC_KEYS)] for name, m in rows.items()]
    )


def _eval(args: argparse.Namespace) -> int:
    from services.planner.baseline import MoveToPose
    from services.planner.evaluate import METRIC_KEYS, evaluate
    from services.planner.experiments import EXECUTION_MODES
    from services.planner.policy import find_shipped_table, load_policy
    from shared.params import load_params

    profile = args.profile or _default_profile()
    params = load_params(profile)
    episodes = args.episodes or params.planner.eval_episodes
    path = args.qtable or find_shipped_table(params)
    policy = load_policy(params, path, EXECUTION_MODES[args.mode].side(params.planner))
    record = 6 if args.plot else 0
    metrics, stats = evaluate(policy, params.planner, episodes, args.seed, record=record)
    result: dict[str, Any] = {k: metrics[k] for k in METRIC_KEYS}
    result["details"] = {k: v for k, v in metrics.items() if k not in METRIC_KEYS}
    result["meta"] = {
        "profile": params.name,
        "qtable": str(path),
        "episodes": episodes,
        "seed": args.seed,
        "mode": args.mode,
    }
    rows: dict[str, dict[str, Any]] = {"Q-learning": metrics}
    if not args.no_baseline:
        base, base_stats = evaluate(
            MoveToPose(params.planner), params.planner, episodes, args.seed, record=record
        )
        result["baseline"] = {"controller": "move_to_pose", **{k: base[k] for k in METRIC_KEYS}}
        rows["move-to-pose baseline"] = base
    if args.plot:
        from services.planner.evaluate import eval_starts
        from services.planner.plots import plot_trajectories

        starts = eval_starts(params.planner, episodes, args.seed)
        runs = {"Q-learning": stats.trajectories}
        if not args.no_baseline:
            runs["move-to-pose"] = base_stats.trajectories
        goals = [(float(starts.gx[i]), float(starts.gy[i])) for i in range(min(record, episodes))]
        plot_trajectories(args.plot, runs, goals, f"evaluation trajectories, profile {params.name}")
        result["meta"]["plot"] = str(args.plot)
    emit(result, args.json, _metrics_table(rows))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from services.planner.bench import bench_decision, bench_training
    from shared.params import load_params

    params = load_params(args.profile or _default_profile())
    episodes = args.episodes or params.planner.episodes
    d = bench_training(params, episodes, args.seed, args.n_envs, args.plain_seconds)
    d.pop("train_result")
    d["decision"] = bench_decision(params, args.decision_states)
    rows = [
        [
            "vectorized numpy",
            d["episodes"],
            d["vectorized_wall_s"],
            d["vectorized_episodes_per_s"],
            d["vectorized_steps_per_s"],
        ],
        [
            "plain per-step",
            d["plain_episodes"],
            d["plain_wall_s"],
            d["plain_episodes_per_s"],
            d["plain_steps_per_s"],
        ],
    ]
    table = markdown_table(["trainer", "episodes", "wall s", "episodes/s", "env steps/s"], rows)
    table += (
        f"\n\nspeed-up at equal environment steps: {d['speedup']:.1f}x "
        f"(plain would need {d['plain_projected_s']:.0f} s)"
    )
    dec = d["decision"]
    table += (
        f"\n\none decision of the service ({dec['profile']}, median over {dec['states']} random states): "
        f"{dec['scalar_median_ms']:.4f} ms; the array path on a batch of one: "
        f"{dec['array_batch_of_one_median_ms']:.4f} ms"
    )
    emit(d, args.json, table)
    return 0


def _experiment(args: argparse.Namespace) -> int:
    from services.planner.experiments import TABLE_ALIASES, TABLES, markdown, run_experiments

    profile = args.profile or _default_profile()
    names = (t.strip() for t in args.tables.split(",") if t.strip())
    tables = tuple(TABLE_ALIASES.get(t, t) for t in names)
    unknown = set(tables) - set(TABLES)
    if unknown:
        raise BadInput(f"goalreach experiment planner: unknown tables {', '.join(sorted(unknown))}")
    variants = [v.strip() for v in args.variants.split(",")] if args.variants else None

    def progress(text: str) -> None:
        log.info("experiment planner: %s", text)

    result = run_experiments(
        profile,
        runs=args.runs,
        seeds=args.seeds,
        episodes=args.episodes,
        eval_episodes=args.eval_episodes,
        eval_seed=args.eval_seed,
        n_envs=args.n_envs,
        jobs=args.jobs,
        qtable=args.qtable,
        tables=tables,
        variants=variants,
        progress=progress,
    )
    md = markdown(result)
    result["markdown"] = md
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        Path(f"{args.out}.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
        Path(f"{args.out}.md").write_text(md)
    emit(result, args.json, md)
    return 0
