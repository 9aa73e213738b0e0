"""Actuator subcommands: ``collect``, ``train ffmap``, ``eval ffmap``, ``bench tracking``, ``bench scg``.

Handlers import their heavy modules lazily (torch only in ``train ffmap`` and ``bench scg``).
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from pathlib import Path
from typing import Any

from services.cli import emit, markdown_table
from shared.exitcodes import BadInput
from shared.settings import TERRAINS

log = logging.getLogger(__name__)
DEFAULT_PLOTS = Path(__file__).resolve().parent / "artifacts" / "bench"
TABLE5_HEADERS = [
    "wheel",
    "train n",
    "val n",
    "test n",
    "best epoch",
    "train MSE",
    "val MSE",
    "test MSE",
    "test MAE",
    "test RMSE",
    "test R^2",
    "p95 |err|",
]


def register(commands: Any, groups: dict[str, Any]) -> None:
    p = commands.add_parser(
        "collect",
        help="record the actuator dataset on the batch robot (paper 4.1)",
        description="Drive the vectorized simulated robot through the paper's data-collection envelope "
        "and record (wheel speed, drive command) pairs for the feedforward maps.",
        epilog="""examples:
  goalreach collect --out runs/data/actuator.npz                 the paper's 1,000,000 ticks (hours)
  goalreach collect --samples 20000 --out /tmp/small.npz --json  a small set in seconds

Progress with rate and time left goes to stderr (a bar on a terminal, a line per tenth otherwise).
""",
    )
    p.add_argument("--samples", type=int, help="robot ticks to record (default: the profile's, 1,000,000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="dataset file (.npz; metadata goes next to it)")
    p.add_argument("--profile", default="paper")
    p.add_argument("--quiet", action="store_true", help="no progress display on stderr")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_collect)

    p = groups["train"].add_parser(
        "ffmap",
        help="train the four DNN feedforward maps with SCG (table 5)",
        description="Train one feedforward map u_FF = f(v_d) per wheel with scaled conjugate gradients "
        "and write them with their metadata (table 5's metrics, the command that regenerates them).",
        epilog="""examples:
  goalreach collect --out runs/data/actuator.npz
  goalreach train ffmap --data runs/data/actuator.npz --jobs 2
  goalreach train ffmap --data /tmp/small.npz --out /tmp/maps --max-epochs 50 --json

Progress per epoch with rate and time left goes to stderr; --resume continues after an interruption.
""",
    )
    p.add_argument("--data", type=Path, required=True, help="a dataset written by 'goalreach collect'")
    p.add_argument("--out", type=Path, help="output directory (default: the shipped artifacts)")
    p.add_argument("--seed", type=int, default=0, help="initialization seed")
    p.add_argument("--profile", default="paper")
    p.add_argument("--wheels", default="0,1,2,3", help="comma-separated wheel indices")
    p.add_argument("--jobs", type=int, default=1, help="wheels trained at once, one process each")
    p.add_argument("--max-epochs", type=int, help="at most this many epochs (default: the profile's)")
    p.add_argument("--time-limit-s", type=float, help="trainscg's time limit per wheel, s (default: none)")
    p.add_argument(
        "--resume", action="store_true", help="continue each wheel from its unfinished checkpoint in --out"
    )
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_train_ffmap)

    p = groups["eval"].add_parser("ffmap", help="metrics of the shipped maps on a fresh dataset's test split")
    p.add_argument("--samples", type=int, default=20000, help="robot ticks of the fresh dataset")
    p.add_argument("--seed", type=int, default=1, help="seed of the fresh dataset (not the training one)")
    p.add_argument("--maps", type=Path, help="map directory (default: the shipped artifacts)")
    p.add_argument("--profile", default="paper")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_eval_ffmap)

    p = groups["bench"].add_parser("tracking", help="tables 12 and 13: FF, FB, FF+FB and a tuned PI")
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt")
    p.add_argument("--seconds", type=float, default=90.0, help="length of the planner-like profile")
    p.add_argument("--seed", type=int, default=1, help="seed of the evaluation profile")
    p.add_argument("--maps", type=Path, help="map directory (default: the shipped artifacts)")
    p.add_argument("--plots", type=Path, default=DEFAULT_PLOTS, help="directory for the PNG plots")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--pi", help="KP,KI: use these PI gains instead of tuning them (default: tuned)")
    p.add_argument("--profile", default="paper")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench_tracking)

    from services.actuator.rac_cli import register_rac

    register_rac(groups["bench"])  # table 13: `bench rac`

    p = groups["bench"].add_parser(
        "turn",
        help="the yaw rate the robot realizes for small turn-in-place commands",
        description="From rest, hold (v = 0, omega) through the actuator core on the simulated robot and "
        "measure the true yaw rate: below about 2 v_s / B the robot does not turn (the planner's "
        "omega_move_radps).",
    )
    p.add_argument("--terrain", choices=[*TERRAINS, "both"], default="both")
    p.add_argument("--rates", help="comma-separated commanded rates in rad/s (default: 0.001 ... 0.05)")
    p.add_argument("--seconds", type=float, default=10.0, help="robot seconds each command is held")
    p.add_argument("--seed", type=int, default=0, help="seed of the robot's sensor noise")
    p.add_argument("--maps", type=Path, help="map directory (default: the shipped artifacts)")
    p.add_argument("--profile", default="paper")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench_turn)

    p = groups["bench"].add_parser("scg", help="SCG epoch time against a float64 matmul probe")
    p.add_argument("--samples", type=int, default=340_000, help="training samples of the synthetic set")
    p.add_argument("--epochs", type=int, default=3, help="SCG epochs timed")
    p.add_argument("--probe-s", type=float, default=2.0, help="seconds of each matmul probe (before, after)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench_scg)


def _params(profile: str) -> Any:
    from shared.params import ParamsError, load_params

    try:
        return load_params(profile)
    except ParamsError as exc:
        raise BadInput(f"goalreach: {exc}") from exc


def _collect(args: argparse.Namespace) -> int:
    from services.actuator.collect import collect

    params = _params(args.profile)
    samples = args.samples if args.samples is not None else params.collection.samples
    data = collect(samples, args.seed, params, progress=not args.quiet)
    path = data.save(args.out)
    meta = {**data.meta, "out": str(path)}
    split = meta["split"]
    table = markdown_table(
        ["subset", "samples", *TERRAINS, "valid per wheel"],
        [
            [name, s["samples"], *(s["by_terrain"][t] for t in TERRAINS), s["valid_per_wheel"]]
            for name, s in split.items()
        ],
    )
    emit(meta, args.json, f"{table}\n\n{meta['samples']} samples in {meta['elapsed_s']:.1f} s -> {path}")
    return 0


def _table5(rows: list[dict[str, Any]], mean: dict[str, Any]) -> str:
    def row(name: Any, r: dict[str, Any]) -> list[Any]:
        keys = ["train_samples", "val_samples", "test_samples", "best_epoch", "train_mse", "val_mse"]
        keys += ["test_mse", "test_mae", "test_rmse", "test_r2", "p95_abs_error"]
        return [name, *[r.get(k, "") for k in keys]]

    return markdown_table(TABLE5_HEADERS, [row(r["wheel"], r) for r in rows] + [row("mean", mean)])


def _train_ffmap(args: argparse.Namespace) -> int:
    from services.actuator.evaluate import record_eval_check
    from services.actuator.ffmap import ARTIFACTS
    from services.actuator.train_ffmap import scg_options, train_all

    params = _params(args.profile)
    try:
        wheels = tuple(int(w) for w in args.wheels.split(","))
    except ValueError as exc:
        raise BadInput(f"goalreach train ffmap: --wheels must be like 0,1,2,3 ({exc})") from exc
    if not all(0 <= w < 4 for w in wheels):
        raise BadInput("goalreach train ffmap: wheel indices are 0-3")
    options = scg_options(
        params.dnn,
        time_s=args.time_limit_s if args.time_limit_s is not None else float("inf"),
        max_epochs=args.max_epochs,
    )
    command = "goalreach " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    summary = train_all(
        args.data,
        params.dnn,
        out_dir=args.out or ARTIFACTS,
        seed=args.seed,
        wheels=wheels,
        options=options,
        progress=not args.quiet,
        command=command,
        profile=params.name,
        jobs=args.jobs,
        resume=args.resume,
    )
    if len(summary["wheels"]) == 4:
        summary["eval_check"] = record_eval_check(args.out or ARTIFACTS, params)
    table = _table5(summary["wheels"], summary["mean"])
    total = summary["training_s_total"]
    emit(summary, args.json, f"{table}\n\ntraining time of the maps: {total:.0f} s (sum over wheels)")
    return 0


def _eval_ffmap(args: argparse.Namespace) -> int:
    from services.actuator.evaluate import evaluate_maps
    from services.actuator.ffmap import FfmapError

    try:
        result = evaluate_maps(args.samples, args.seed, _params(args.profile), args.maps)
    except FfmapError as exc:
        raise BadInput(f"goalreach eval ffmap: {exc}") from exc
    headers = ["wheel", "test n", "test MSE", "test MAE", "test RMSE", "test R^2", "p95 |err|"]
    keys = ["test_samples", "test_mse", "test_mae", "test_rmse", "test_r2", "p95_abs_error"]
    rows = [[r["wheel"], *[r[k] for k in keys]] for r in result["wheels"]]
    rows.append(["mean", "", *[result["mean"][k] for k in keys[1:]]])
    emit(result, args.json, markdown_table(headers, rows))
    return 0


def _bench_tracking(args: argparse.Namespace) -> int:
    from services.actuator.bench import bench_tracking
    from services.actuator.ffmap import ARTIFACTS, FfmapError, load_maps

    params = _params(args.profile)
    try:
        maps = load_maps(args.maps or ARTIFACTS)
    except FfmapError as exc:
        raise BadInput(f"goalreach bench tracking: {exc}") from exc
    gains = None
    if args.pi:
        try:
            kp, ki = (float(x) for x in args.pi.split(","))
        except ValueError as exc:
            raise BadInput("goalreach bench tracking: --pi needs KP,KI") from exc
        gains = (kp, ki)
    result = bench_tracking(
        args.terrain,
        params,
        maps,
        seconds=args.seconds,
        plots=None if args.no_plots else args.plots,
        seed=args.seed,
        pi_gains=gains,
    )
    headers = [
        "controller",
        "side RMSE",
        "linear RMSE",
        "angular RMSE",
        "max side err",
        "overshoot",
        "SS err",
    ]
    headers += ["peak time", "max overshoot", "settling", "step SS err"]
    rows = []
    for name, m in result["controllers"].items():
        s = m["step"]
        rows.append(
            [
                name,
                m["side_rmse_mps"],
                m["linear_rmse_mps"],
                m["angular_rmse_radps"],
                m["max_side_error_mps"],
                m["overshoot_mps"],
                m["steady_state_error_mps"],
                s["peak_time_s"],
                s["max_overshoot_mps"],
                s["settling_time_s"],
                s["steady_state_error_mps"],
            ]
        )
    tuning = result["pi_tuning"]
    note = f"PI gains Kp {tuning['kp']}, Ki {tuning['ki']}; terrain {result['terrain']}"
    emit(result, args.json, f"{markdown_table(headers, rows)}\n\n{note}")
    return 0


def _bench_scg(args: argparse.Namespace) -> int:
    from services.actuator.train_ffmap import bench_epoch

    result = bench_epoch(args.samples, args.epochs, probe_s=args.probe_s)
    table = markdown_table(
        ["samples", "epoch s", "GFLOP/epoch", "GFLOP/s", "probe GFLOP/s", "x probe bound", "x matmul-only"],
        [
            [
                result["samples"],
                result["epoch_s_median"],
                result["epoch_gflop"],
                result["epoch_gflops_achieved"],
                result["matmul_probe_gflops"],
                result["ratio_to_probe_bound"],
                result["ratio_to_matmul_only"],
            ]
        ],
    )
    emit(result, args.json, table)
    return 0


def _bench_turn(args: argparse.Namespace) -> int:
    from services.actuator.ffmap import ARTIFACTS, FfmapError, load_maps
    from services.actuator.turn_bench import DEFAULT_RATES, bench_turn

    params = _params(args.profile)
    try:
        maps = load_maps(args.maps or ARTIFACTS)
    except FfmapError as exc:
        raise BadInput(f"goalreach bench turn: {exc}") from exc
    try:
        rates = [float(x) for x in args.rates.split(",")] if args.rates else list(DEFAULT_RATES)
    except ValueError as exc:
        raise BadInput(f"goalreach bench turn: --rates must be numbers separated by commas ({exc})") from exc
    if not rates or any(not 0.0 < r <= params.planner.omega_max_radps for r in rates):
        top = params.planner.omega_max_radps
        raise BadInput(f"goalreach bench turn: every rate must be in (0, {top}] rad/s")
    if args.seconds <= 0:
        raise BadInput("goalreach bench turn: --seconds must be positive")
    terrains = list(TERRAINS) if args.terrain == "both" else [args.terrain]
    result = bench_turn(params, maps, terrains, rates, args.seconds, args.seed)
    rows = [
        [t, r["commanded_radps"], r["achieved_radps"], r["ratio"]]
        for t, block in result["terrains"].items()
        for r in block["rows"]
    ]
    table = markdown_table(["terrain", "commanded (rad/s)", "achieved (rad/s)", "ratio"], rows)
    firsts = ", ".join(f"{t}: {b['first_turning_radps']}" for t, b in result["terrains"].items())
    taper = result["taper_rate_radps"]
    table += f"\n\nfirst rate that turns the robot: {firsts}; 2 v_s / B = {taper:.4f} rad/s"
    emit(result, args.json, table)
    return 0
