"""``goalreach bench stereo``: where the stereo odometry's time goes, and what each setting costs in accuracy.

Offline tooling, not part of the service. It runs :class:`~services.localization.stereo.StereoVO` over a
KITTI-format excerpt (the folder ``goalreach eval stereo`` reads) on one core (``cv2.setNumThreads(1)``; the
numpy work in the core uses no BLAS-sized products) and reports per-frame wall time, split into the stages
of :data:`~services.localization.stereo.STAGES`, at the excerpt's own resolution and resampled to the
simulated camera's (640 x 480 by default): the images are resized with ``cv2.INTER_AREA`` (or cropped
about the centre with ``--crop``) and the intrinsics scaled or shifted to match, so accuracy is measured
there too. Timings are medians over all frames, each measured ``--repeats`` times (the median of the
repeats is reported): the machine is shared and noisy. ``--sweep`` adds the accuracy-speed table of
:data:`CONFIGS`.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.cli import emit, markdown_table
from services.localization import trajectory as tr
from services.localization.cli import find_sequence, read_gray
from services.localization.stereo import (
    CAMERA_PARAMS,
    STAGES,
    CalibError,
    StereoCalib,
    StereoParams,
    StereoVO,
)
from shared.messages import TrackingState

log = logging.getLogger("goalreach.localization.bench")

PROG = "goalreach bench stereo"

# The reference is ORB-SLAM3's published KITTI stereo front end (2000 features, scale 1.2, 8 levels, FAST
# 20 / 7); every other row changes one thing against it.
CONFIGS: dict[str, StereoParams] = {
    "reference (2000 f, 1.2, 8 levels, FAST 20/7)": StereoParams(),
    "no FAST-7 fall-back": StereoParams(fast_threshold_min=0),
    "over-detect 2x (not 4x)": StereoParams(overdetect=2.0),
    "1200 features (ORB-SLAM3 EuRoC)": StereoParams(n_features=1200),
    "1000 features": StereoParams(n_features=1000),
    "6 levels": StereoParams(n_levels=6),
    "4 levels": StereoParams(n_levels=4),
    "no guided second pass": StereoParams(guided_radius_px=0.0),
    "1200 f, 4 levels": StereoParams(n_features=1200, n_levels=4),
    "1200 f, 4 levels, fall-back on level 0 only": StereoParams(
        n_features=1200, n_levels=4, fallback_levels=1
    ),
    "camera preset: 1200 f, 4 levels, no fall-back": CAMERA_PARAMS,
}
# The default table: the reference and the preset the 640 x 480 camera runs with.
DEFAULTS = {"reference": StereoParams(), "camera": CAMERA_PARAMS}


@dataclass(frozen=True)
class Excerpt:
    """Stereo pairs in memory with their calibration and ground truth."""

    name: str
    calib: StereoCalib
    pairs: list[tuple[np.ndarray, np.ndarray]]
    truth: np.ndarray  # (N, 4, 4)

    @property
    def size(self) -> str:
        h, w = self.pairs[0][0].shape
        return f"{w}x{h}"


def load_excerpt(data: Path, frames: int | None = None) -> Excerpt:
    """The excerpt's pairs, calibration and poses; ValueError or CalibError saying what is wrong."""
    seq = find_sequence(data, frames)
    calib = StereoCalib.from_kitti(seq.calib_path)
    truth = tr.load_kitti_poses(seq.poses_path)
    n = len(seq.left)
    if len(truth) < n:
        raise ValueError(f"{seq.poses_path} has {len(truth)} poses for {n} image pairs")
    pairs = [(read_gray(a), read_gray(b)) for a, b in zip(seq.left, seq.right, strict=True)]
    return Excerpt(data.name, calib, pairs, truth[:n])


def resample(excerpt: Excerpt, width: int, height: int = 0, crop: bool = False) -> Excerpt:
    """The excerpt at ``width`` x ``height`` px (0: the height that keeps the aspect): resized with area
    averaging and the intrinsics scaled per axis, or, with ``crop``, cut about the centre (only smaller)
    with the principal point shifted. The baseline and the poses stay."""
    h0, w0 = excerpt.pairs[0][0].shape
    c = excerpt.calib
    if crop:
        height = height or h0
        if width > w0 or height > h0:
            raise ValueError(f"cannot crop {w0}x{h0} to {width}x{height}")
        x0, y0 = (w0 - width) // 2, (h0 - height) // 2
        calib = StereoCalib(c.fx, c.fy, c.cx - x0, c.cy - y0, c.baseline_m)
        pairs = [
            (
                np.ascontiguousarray(a[y0 : y0 + height, x0 : x0 + width]),
                np.ascontiguousarray(b[y0 : y0 + height, x0 : x0 + width]),
            )
            for a, b in excerpt.pairs
        ]
    else:
        height = height or round(h0 * width / w0)
        sx, sy = width / w0, height / h0
        # Pixel centres: x' + 0.5 = sx (x + 0.5).
        calib = StereoCalib(
            c.fx * sx, c.fy * sy, (c.cx + 0.5) * sx - 0.5, (c.cy + 0.5) * sy - 0.5, c.baseline_m
        )
        size = (width, height)
        pairs = [
            (
                cv2.resize(a, size, interpolation=cv2.INTER_AREA),
                cv2.resize(b, size, interpolation=cv2.INTER_AREA),
            )
            for a, b in excerpt.pairs
        ]
    return Excerpt(excerpt.name, calib, pairs, excerpt.truth)


def run_once(excerpt: Excerpt, params: StereoParams) -> dict[str, Any]:
    """One pass over the excerpt: per-frame ms (total and per stage), accuracy and tracking."""
    vo = StereoVO(excerpt.calib, params, timer=time.perf_counter)
    total_ms: list[float] = []
    stage_ms: dict[str, list[float]] = {s: [] for s in STAGES}
    poses = []
    counts = dict.fromkeys(TrackingState, 0)
    cpu_ms: list[float] = []
    for left, right in excerpt.pairs:
        t0, c0 = time.perf_counter(), time.thread_time()
        frame = vo.process(left, right)
        total_ms.append(1000.0 * (time.perf_counter() - t0))
        # CPU time of this thread as well: on a shared machine wall time also counts other processes.
        cpu_ms.append(1000.0 * (time.thread_time() - c0))
        for s in STAGES:
            stage_ms[s].append(vo.stage_ms[s])
        poses.append(frame.pose)
        counts[frame.tracking] += 1
    est = np.asarray(poses)
    return {
        "ms_median": float(np.median(total_ms)),
        "ms_p95": float(np.percentile(total_ms, 95)),
        "cpu_ms_median": float(np.median(cpu_ms)),
        "cpu_ms_p95": float(np.percentile(cpu_ms, 95)),
        "stage_ms_median": {s: float(np.median(v)) for s, v in stage_ms.items()},
        "ate_rmse_m": tr.ate_rmse(excerpt.truth, est),
        "rpe_rmse_m": tr.rpe(excerpt.truth, est).rmse_m,
        "tracked": counts[TrackingState.OK],
        "frames": len(excerpt.pairs),
        "resets": vo.resets,
    }


def measure(excerpt: Excerpt, params: StereoParams, repeats: int) -> dict[str, Any]:
    """:func:`run_once` ``repeats`` times; the timings are the medians over the repeats. The odometry is
    deterministic, so accuracy and tracking come from the first run (and are checked to repeat)."""
    runs = [run_once(excerpt, params) for _ in range(max(1, repeats))]
    out = dict(runs[0])
    for key in ("ate_rmse_m", "rpe_rmse_m", "tracked"):
        if any(r[key] != out[key] for r in runs):
            log.warning("%s differs between repeats: %s", key, [r[key] for r in runs])
    out["ms_median"] = float(np.median([r["ms_median"] for r in runs]))
    for key in ("ms_p95", "cpu_ms_median", "cpu_ms_p95"):
        out[key] = float(np.median([r[key] for r in runs]))
    out["stage_ms_median"] = {s: float(np.median([r["stage_ms_median"][s] for r in runs])) for s in STAGES}
    out["size"] = excerpt.size
    return out


def bench_stereo(args: argparse.Namespace) -> int:
    """The command: arguments as registered in :mod:`services.localization.cli`."""
    cv2.setNumThreads(1)
    try:
        native = load_excerpt(args.data, args.frames)
        variants = [native]
        if args.width:
            variants.append(resample(native, args.width, args.height, args.crop))
    except (ValueError, CalibError) as exc:
        raise SystemExit(f"{PROG}: {exc}") from exc
    if args.repeats < 1:
        raise SystemExit(f"{PROG}: --repeats must be at least 1, got {args.repeats}")
    log.info(
        "bench stereo: %d frames of %s at %s",
        len(native.pairs),
        native.name,
        ", ".join(v.size for v in variants),
    )
    stages = [
        {"params": name, **measure(v, params, args.repeats)}
        for name, params in DEFAULTS.items()
        for v in variants
    ]
    result: dict[str, Any] = {"data": str(args.data), "frames": len(native.pairs), "repeats": args.repeats}
    result["stages"] = stages
    if args.sweep:
        sweep = []
        for name, params in CONFIGS.items():
            row: dict[str, Any] = {"config": name}
            for v in variants:
                m = measure(v, params, args.repeats)
                log.info(
                    "bench stereo: %s at %s: %.1f ms, ATE %.3f m",
                    name,
                    v.size,
                    m["ms_median"],
                    m["ate_rmse_m"],
                )
                row[v.size] = {
                    k: m[k]
                    for k in (
                        "ms_median",
                        "ms_p95",
                        "cpu_ms_median",
                        "cpu_ms_p95",
                        "ate_rmse_m",
                        "rpe_rmse_m",
                    )
                    + ("tracked", "resets")
                }
            sweep.append(row)
        result["sweep"] = sweep
    emit(result, args.json, _tables(result, [v.size for v in variants]))
    return 0


def _tables(result: dict[str, Any], sizes: list[str]) -> str:
    stage_rows = [
        [
            m["params"],
            m["size"],
            *(m["stage_ms_median"][s] for s in STAGES),
            m["ms_median"],
            m["ms_p95"],
            m["cpu_ms_median"],
            m["ate_rmse_m"],
            f"{m['tracked']}/{m['frames']}",
        ]
        for m in result["stages"]
    ]
    text = "median ms per frame on one core (wall; cpu: this thread's CPU time):\n\n" + markdown_table(
        ["params", "size", *STAGES, "total", "p95", "cpu", "ATE (m)", "tracked"], stage_rows
    )
    if "sweep" in result:
        headers = ["configuration"]
        for size in sizes:
            headers += [
                f"ms median / p95 at {size}",
                f"cpu ms median / p95 at {size}",
                f"ATE / RPE (m) at {size}",
                f"tracked at {size}",
            ]
        rows = []
        for row in result["sweep"]:
            cells: list[Any] = [row["config"]]
            for size in sizes:
                m = row[size]
                cells += [
                    f"{m['ms_median']:.1f} / {m['ms_p95']:.1f}",
                    f"{m['cpu_ms_median']:.1f} / {m['cpu_ms_p95']:.1f}",
                    f"{m['ate_rmse_m']:.3f} / {m['rpe_rmse_m']:.4f}",
                    f"{m['tracked']}/{result['frames']}",
                ]
            rows.append(cells)
        text += "\n\n" + markdown_table(headers, rows)
    return text
