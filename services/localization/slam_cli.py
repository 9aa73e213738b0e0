"""``goalreach eval slam``: the paper's SLAM table (section 2, its localization results), regenerated.

The paper reports, for ORB-SLAM3 on its robot: pose rate 20 Hz, 2000 features, keyframe APE 0.5428 m,
odometry APE 0.5028 m and RPE 0.1096 m on sequence 3, and 3 of 7 possible loops closed. Here a field sequence
is first driven in the closed loop (lockstep, stand-in localization, the paper's pose fault at its goal, so
that the mission ends with the return to the start where a loop can close; ``--park-heading start``, the
default, turns the robot at the safe site to the heading it started with, so that it sees its first views
again) to record the robot's ground-truth path; that path is then rendered frame by frame by the camera's
renderer (the same deterministic world the camera process renders) and fed to the SLAM back end and, as
the baseline, to the frame-to-keyframe odometry. Metrics follow evo's definitions
(:mod:`services.localization.slam_eval`): keyframe APE and odometry APE after a rigid SE(3) alignment
without scale, RPE over one frame, loops closed against possible, false closures, tracking losses and
relocalizations. ``--truth FILE`` replays a recorded ``robot.jsonl`` instead of driving; ``--kitti DIR``
adds the same metrics on a KITTI-format excerpt.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from services.cli import emit, markdown_table
from shared.settings import TERRAINS

log = logging.getLogger("goalreach.localization.slam")

# The paper's SLAM table (its sequence 3 and full dataset on the robot; ORB-SLAM3 stereo).
PAPER = {
    "pose_rate_hz": 20.0,
    "features": 2000,
    "keyframe_ape_m": 0.5428,
    "odometry_ape_m": 0.5028,
    "rpe_m": 0.1096,
    "loops": "3 / 7",
}


def register(groups: dict[str, Any]) -> None:
    p = groups["eval"].add_parser(
        "slam",
        help="the paper's SLAM table: keyframe / odometry APE, RPE, loops, losses on a field sequence",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt", help="field sequence and world")
    p.add_argument("--seed", type=int, default=0, help="seed of the closed-loop drive and of the rendering")
    p.add_argument(
        "--truth", type=Path, help="replay this recorded robot.jsonl instead of driving the sequence"
    )
    p.add_argument(
        "--park-heading",
        choices=["none", "start"],
        default="start",
        help="the drive's safe site parking heading: start (default: at the safe site the robot turns in "
        "place to the heading it started with, so the return can close a loop) or none (the paper's safe "
        "site: it rests facing wherever it arrived; no loop is possible on the field sequences)",
    )
    p.add_argument("--frames", type=int, default=0, help="only the first N frames (0: all)")
    p.add_argument("--kitti", type=Path, help="also evaluate on this KITTI-format excerpt")
    p.add_argument("--threaded", action="store_true", help="mapping in its thread (as in real time)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs/eval-slam"),
        help="drive logs, plot, result.json (default: runs/eval-slam)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_eval_slam)


def drive_truth(terrain: str, seed: int, out: Path, park: str = "none") -> Path:
    """Drive the field sequence in the closed loop (stand-in localization) and return its robot record;
    ``park`` is the safe site's parking heading (``--park-heading``)."""
    from services.experiments.runner import Spec, run_experiment
    from services.experiments.sequences import FIELD, park_heading

    seq = FIELD[terrain]
    heading = park_heading(park, seq.start_heading_rad)
    spec = Spec(
        terrain=terrain,
        goals=list(seq.goals),
        seed=seed,
        fault="pose_jump",
        fault_goal=seq.fault_goal,
        park_heading_rad=heading,
        out_dir=out / (f"drive-{terrain}-seed{seed}" + ("" if heading is None else "-park")),
    )
    log.info(
        "driving the %s field sequence (seed %d, parking heading %s) to record its ground truth",
        terrain,
        seed,
        park,
    )
    run_experiment(spec)
    return spec.out_dir / "record" / "robot.jsonl"  # type: ignore[operator]


def _public(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if not k.startswith("_")}


def _eval_slam(args: argparse.Namespace) -> int:
    from services.localization.slam_eval import evaluate_kitti, evaluate_rendered, load_truth

    args.out.mkdir(parents=True, exist_ok=True)
    record = args.truth or drive_truth(args.terrain, args.seed, args.out, args.park_heading)
    truth = load_truth(record)
    if args.frames:
        truth = truth[: args.frames]
    if len(truth) < 10:
        raise SystemExit(f"goalreach eval slam: {record} has {len(truth)} truth frames; need at least 10")
    log.info("rendering and tracking %d frames of the %s world", len(truth), args.terrain)
    field = evaluate_rendered(args.terrain, truth, seed=args.seed, threaded=args.threaded)
    tag = "" if args.truth or args.park_heading == "none" else "_park"
    plot = args.out / f"slam_{args.terrain}{tag}.png"
    _plot(plot, field["_trajectories"], f"SLAM back end, {args.terrain} field sequence, seed {args.seed}")
    result: dict[str, Any] = {
        "terrain": args.terrain,
        "seed": args.seed,
        "park_heading": None if args.truth else args.park_heading,
        "truth": str(record),
        "source": f"rendered replay of the recorded path {record}"
        if args.truth
        else "rendered replay of the closed-loop ground truth (stand-in drive, governed planner)",
        "field": _public(field),
        "paper": PAPER,
        "plot": str(plot),
    }
    if args.kitti is not None:
        result["kitti"] = _public(evaluate_kitti(args.kitti))
    (args.out / f"result_{args.terrain}{tag}.json").write_text(json.dumps(result, default=str))
    emit(result, args.json, _table(result))
    return 0


def _rate(ms: float) -> float:
    return 1000.0 / ms if ms > 0 else float("nan")


def _table(result: dict[str, Any]) -> str:
    f = result["field"]
    vo = f.get("vo", {})
    st = f.get("stats", {})
    med, p95 = f["process_ms_median"], f["process_ms_p95"]
    rows: list[list[Any]] = [
        [
            "pose rate (frames processed per second, median / p95 ms)",
            "20 Hz",
            f"{_rate(med):.0f} Hz ({med:.1f} / {p95:.1f} ms)",
            "-",
        ],
        ["features per image", 2000, 1200, 1200],
        ["keyframes", "-", f["keyframes"], "-"],
        ["keyframe APE, m", PAPER["keyframe_ape_m"], f["keyframe_ape_m"], "-"],
        ["odometry APE, m", PAPER["odometry_ape_m"], f["odometry_ape_m"], vo.get("odometry_ape_m", "-")],
        ["RPE per frame, m", PAPER["rpe_m"], f["rpe_m"], vo.get("rpe_m", "-")],
        ["end error (no alignment), m", "-", f["end_error_m"], vo.get("end_error_m", "-")],
        [
            "loops closed / possible",
            PAPER["loops"],
            f"{f['loop_events_closed']} / {f['loop_events_possible']} ({f['loops_closed']} accepted)",
            "-",
        ],
        ["false loop closures", "-", f["false_loops"], "-"],
        ["tracking losses", "-", f["tracking_losses"], "-"],
        ["relocalizations", "-", st.get("relocalizations", "-"), "-"],
    ]
    text = markdown_table(
        ["metric", "paper (ORB-SLAM3, robot)", "ours: SLAM back end", "ours: odometry"], rows
    )
    head = (
        f"SLAM in the {result['terrain']} world (seed {result['seed']}), {f['frames']} frames, "
        f"{f['path_length_m']:.1f} m; {result['source']}; plot {result['plot']}\n\n"
    )
    if "kitti" in result:
        k = result["kitti"]
        kv = k.get("vo", {})
        text += "\n\nKITTI excerpt (reference front end, ORB-SLAM3's KITTI settings):\n\n" + markdown_table(
            ["metric", "SLAM back end", "odometry"],
            [
                ["keyframe APE, m", k["keyframe_ape_m"], "-"],
                ["odometry APE, m", k["odometry_ape_m"], kv.get("odometry_ape_m", "-")],
                ["RPE per frame, m", k["rpe_m"], kv.get("rpe_m", "-")],
                ["end error, m", k["end_error_m"], kv.get("end_error_m", "-")],
                ["ms per frame, median", k["process_ms_median"], "-"],
            ],
        )
    return head + text


def _plot(path: Path, traj: dict[str, np.ndarray], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    # Camera frame: x right, z forward; the ground plane is (x, z).
    for name, style in (("truth", "k-"), ("vo", "C1--"), ("slam", "C0-")):
        if name in traj and len(traj[name]):
            T = traj[name]
            ax.plot(T[:, 0, 3], T[:, 2, 3], style, lw=1.2, label=name)
    kf = traj.get("kf")
    if kf is not None and len(kf):
        ax.plot(kf[:, 0, 3], kf[:, 2, 3], "C0.", ms=3, label="keyframes (optimised)")
    ax.set_xlabel("x (camera right), m")
    ax.set_ylabel("z (camera forward), m")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
