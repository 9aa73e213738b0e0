"""Localization subcommands: ``goalreach eval stereo``, the stereo odometry core on a KITTI-format excerpt,
and ``goalreach bench stereo``, its speed per stage and the accuracy-speed sweep (:mod:`.bench`).

The folder holds ``image_l/*.png`` and ``image_r/*.png`` (rectified 8-bit pairs with the same names),
``calib.txt`` (P0 and P1, row-major 3x4) and ``poses.txt`` (the ground truth, one KITTI pose per frame). The
command runs :class:`~services.localization.stereo.StereoVO` over the pairs and reports the evo metrics of
:mod:`services.localization.trajectory`; it writes the estimate as ``trajectory.txt`` (KITTI format) and a
plot ``trajectory.png`` into ``--out``. Progress is logged on stderr; ``--json`` prints one JSON object.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.cli import emit, markdown_table

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger("goalreach.localization")

PROG = "goalreach eval stereo"
DEFAULT_OUT = Path("runs/eval-stereo")
DEFAULT_DATA = Path("../shared/datasets/kitti-stereo-excerpt-1")
PROGRESS_EVERY = 10


def register(commands: Any, groups: dict[str, Any]) -> None:
    from services.localization.slam_cli import register as register_slam
    from services.localization.slam_turns import register as register_turns

    register_slam(groups)
    register_turns(groups)
    p = groups["eval"].add_parser(
        "stereo", help="stereo visual odometry on a KITTI-format excerpt: ATE, RPE, tracking, timing"
    )
    p.add_argument(
        "--data", type=Path, required=True, help="folder with image_l/, image_r/, calib.txt and poses.txt"
    )
    p.add_argument("--frames", type=int, help="use the first N frames (default: all)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT})")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_eval_stereo)

    p = groups["bench"].add_parser(
        "stereo", help="stereo odometry ms per stage on one core, and the accuracy-speed sweep (--sweep)"
    )
    p.add_argument(
        "--data", type=Path, default=DEFAULT_DATA, help=f"KITTI-format folder (default: {DEFAULT_DATA})"
    )
    p.add_argument("--frames", type=int, help="use the first N frames (default: all)")
    p.add_argument(
        "--width", type=int, default=640, help="also resampled to this width (default 640; 0: off)"
    )
    p.add_argument(
        "--height",
        type=int,
        default=480,
        help="resampled height (default 480, the camera's; 0: keep the aspect)",
    )
    p.add_argument("--crop", action="store_true", help="crop about the centre instead of resizing")
    p.add_argument("--repeats", type=int, default=3, help="runs per measurement, median reported (default 3)")
    p.add_argument(
        "--sweep", action="store_true", help="also the accuracy-speed table over the configurations"
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench_stereo)


def _bench_stereo(args: argparse.Namespace) -> int:
    from services.localization.bench import bench_stereo

    return bench_stereo(args)


@dataclass(frozen=True)
class Sequence:
    """A stereo sequence on disk: image pairs by frame, calibration, ground truth."""

    left: list[Path]
    right: list[Path]
    calib_path: Path
    poses_path: Path


def find_sequence(data: Path, frames: int | None) -> Sequence:
    """The first ``frames`` pairs of a KITTI-format folder; ValueError saying what is missing or wrong."""
    if not data.is_dir():
        raise ValueError(f"no data folder {data}")
    folders = {side: data / f"image_{side}" for side in ("l", "r")}
    for side, folder in folders.items():
        if not folder.is_dir():
            raise ValueError(f"{data} has no image_{side}/ folder (expected image_l/ and image_r/ with PNGs)")
    left = sorted(folders["l"].glob("*.png"))
    right = sorted(folders["r"].glob("*.png"))
    if not left or not right:
        raise ValueError(f"no images in {data}: image_l/ has {len(left)} PNGs, image_r/ has {len(right)}")
    if len(left) != len(right):
        raise ValueError(f"unequal image counts: image_l/ has {len(left)} PNGs, image_r/ has {len(right)}")
    unpaired = [a.name for a, b in zip(left, right, strict=True) if a.name != b.name]
    if unpaired:
        raise ValueError(f"left and right image names differ, first at {unpaired[0]}")
    for name in ("calib.txt", "poses.txt"):
        if not (data / name).is_file():
            raise ValueError(f"{data} has no {name}")
    if frames is not None:
        if frames < 2:
            raise ValueError(f"--frames must be at least 2, got {frames}")
        if frames > len(left):
            raise ValueError(f"--frames {frames} but {data} has only {len(left)} pairs")
        left, right = left[:frames], right[:frames]
    return Sequence(left, right, data / "calib.txt", data / "poses.txt")


def read_gray(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    return image


def _eval_stereo(args: argparse.Namespace) -> int:
    import numpy as np

    from services.localization import trajectory as tr
    from services.localization.stereo import CalibError, ImageError, StereoCalib, StereoVO
    from shared.messages import TrackingState

    try:
        seq = find_sequence(args.data, args.frames)
        calib = StereoCalib.from_kitti(seq.calib_path)
        ref_all = tr.load_kitti_poses(seq.poses_path)
        n_images = len(sorted((args.data / "image_l").glob("*.png")))
        if len(ref_all) != n_images:
            raise ValueError(f"{seq.poses_path} has {len(ref_all)} poses for {n_images} image pairs")
    except (ValueError, CalibError) as exc:
        raise SystemExit(f"{PROG}: {exc}") from exc
    n = len(seq.left)
    ref = ref_all[:n]
    log.info(
        "eval stereo: %d frames from %s, baseline %.3f m, fx %.1f px",
        n,
        args.data,
        calib.baseline_m,
        calib.fx,
    )

    vo = StereoVO(calib)
    poses, inliers, wall_ms = [], [], []
    counts = {state: 0 for state in TrackingState}
    for i, (left_path, right_path) in enumerate(zip(seq.left, seq.right, strict=True)):
        try:
            left, right = read_gray(left_path), read_gray(right_path)
            t0 = time.perf_counter()
            frame = vo.process(left, right)
            wall_ms.append(1000.0 * (time.perf_counter() - t0))
        except (ValueError, ImageError) as exc:
            raise SystemExit(f"{PROG}: frame {left_path.name}: {exc}") from exc
        poses.append(frame.pose)
        counts[frame.tracking] += 1
        if i > 0:
            inliers.append(frame.n_inliers)
        if (i + 1) % PROGRESS_EVERY == 0 or i + 1 == n:
            log.info(
                "eval stereo: %d/%d frames, %s, %d stereo points, %d inliers, %.0f ms/frame",
                i + 1,
                n,
                frame.tracking.value,
                frame.n_stereo,
                frame.n_inliers,
                float(np.median(wall_ms)),
            )
    est = np.asarray(poses)
    rel = tr.rpe(ref, est, delta=1)
    length = tr.path_length(ref)
    drift = float(np.linalg.norm(est[-1, :3, 3] - ref[-1, :3, 3]))

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tr.save_kitti_poses(out / "trajectory.txt", est)
    plot = out / "trajectory.png"
    _plot(plot, ref, est, f"stereo VO on {args.data.name}, {n} frames")
    result: dict[str, Any] = {
        "frames": n,
        "ate_rmse_m": tr.ate_rmse(ref, est),
        "rpe_rmse_m": rel.rmse_m,
        "rpe_pct": rel.pct,
        "path_length_m": length,
        "final_drift_pct": 100.0 * drift / length if length > 0 else float("nan"),
        "tracking": {
            "ok": counts[TrackingState.OK],
            "recently_lost": counts[TrackingState.RECENTLY_LOST],
            "lost": counts[TrackingState.LOST],
            "resets": vo.resets,
        },
        "median_inliers": float(np.median(inliers)) if inliers else 0.0,
        "ms_per_frame_median": float(np.median(wall_ms)),
        "out_dir": _display_path(out),
        "plots": [_display_path(plot)],
    }
    emit(result, args.json, _table(result, counts[TrackingState.NOT_INITIALIZED]))
    return 0


def _table(result: dict[str, Any], not_initialized: int) -> str:
    t = result["tracking"]
    rows = [
        ["frames", result["frames"]],
        ["ATE RMSE (m, SE(3)-aligned)", result["ate_rmse_m"]],
        ["RPE RMSE (m per frame)", result["rpe_rmse_m"]],
        ["RPE (% of distance)", result["rpe_pct"]],
        ["path length (m)", result["path_length_m"]],
        ["final drift (% of path)", result["final_drift_pct"]],
        ["tracking OK / recently lost / lost", f"{t['ok']} / {t['recently_lost']} / {t['lost']}"],
        ["resets", t["resets"]],
        ["median PnP inliers", result["median_inliers"]],
        ["ms per frame (median)", result["ms_per_frame_median"]],
    ]
    if not_initialized:
        rows.insert(7, ["not initialized", not_initialized])
    table = markdown_table(["metric", "value"], rows)
    return table + f"\n\ntrajectory and plot in {result['out_dir']}: trajectory.txt, trajectory.png"


def _plot(path: Path, ref: np.ndarray, est: np.ndarray, title: str) -> None:
    """Top view (x right, z forward) of the truth and the estimate, and the per-frame position error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from services.localization import trajectory as tr

    raw = tr.translation_errors(ref, est, align_first=False)
    aligned = tr.translation_errors(ref, est, align_first=True)
    fig, (top, err) = plt.subplots(1, 2, figsize=(11, 5))
    top.plot(ref[:, 0, 3], ref[:, 2, 3], lw=1.5, label="ground truth")
    top.plot(est[:, 0, 3], est[:, 2, 3], lw=1.0, ls="--", label="stereo VO")
    top.plot(ref[0, 0, 3], ref[0, 2, 3], "o", color="k", ms=5)
    top.set_xlabel("x (m, right)")
    top.set_ylabel("z (m, forward)")
    top.grid(True, alpha=0.3)
    top.legend(loc="best", fontsize=8)
    # Not to scale: on a straight drive an equal aspect would hide the lateral error.
    top.set_title("top view (x stretched)")
    err.plot(raw, lw=1.0, label="as estimated (same start)")
    err.plot(aligned, lw=1.0, label="after SE(3) alignment (ATE)")
    err.set_xlabel("frame")
    err.set_ylabel("position error (m)")
    err.grid(True, alpha=0.3)
    err.legend(loc="best", fontsize=8)
    err.set_title("translation error")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _display_path(path: Path) -> str:
    """A path relative to the working directory when it lies inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
