"""Offline evaluation of the SLAM back end: rendered replays of ground-truth paths, and KITTI excerpts.

Not part of the deployed service (it renders frames and reads files). Metrics with evo's definitions
(:mod:`services.localization.trajectory`): keyframe APE (RMSE of the final, optimised keyframe positions
after Umeyama SE(3) alignment without scale), odometry APE (every frame's pose as it was output, aligned the
same way), RPE over one frame (translation RMSE), the end error without alignment, tracking losses,
relocalizations, and loops closed against possible.

A loop is *possible* at a keyframe when, by ground truth, an earlier keyframe at least
``SlamParams.loop_min_kf_gap`` keyframes older was within 2 m and 30 degrees of it (the same view); an
accepted loop is *false* when its two keyframes are farther apart than 3 m or 45 degrees by ground truth.

    .venv/bin/python -m services.localization.slam_eval rendered --terrain soft --truth .../robot.jsonl
    .venv/bin/python -m services.localization.slam_eval kitti
    .venv/bin/python -m services.localization.slam_eval bench --frames 300 [--modes inline,process] [--json]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from services.cli import emit, markdown_table
from services.localization.cli import read_gray
from services.localization.slam import MAPPINGS, Mapping, SlamParams, StereoSLAM
from services.localization.stereo import CAMERA_PARAMS, StereoCalib, StereoParams, StereoVO
from services.localization.trajectory import ate_rmse, load_kitti_poses, path_length, rpe
from shared.messages import TrackingState

log = logging.getLogger("goalreach.localization.slam_eval")

FloatArray = NDArray[np.float64]
KITTI = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "kitti-stereo-excerpt-1"


def load_truth(robot_jsonl: Path) -> FloatArray:
    """(N, 3) x_m, y_m, theta_rad of the ``truth`` lines of a recorded robot stream (20 Hz)."""
    rows = []
    with Path(robot_jsonl).open() as f:
        for line in f:
            if '"truth"' not in line:
                continue
            d = json.loads(line)
            if d.get("topic") != "truth":
                continue
            m = d["msg"]
            rows.append((m["x_m"], m["y_m"], m["theta_rad"]))
    return np.asarray(rows, np.float64).reshape(-1, 3)


def planar(x: float, y: float, th: float) -> FloatArray:
    T = np.eye(4)
    c, s = math.cos(th), math.sin(th)
    T[:2, :2] = ((c, -s), (s, c))
    T[0, 3], T[1, 3] = x, y
    return T


def camera_truth(truth: FloatArray, T_body_cam: FloatArray) -> FloatArray:
    """The left camera's true poses relative to the first camera (the SLAM's map frame), (N, 4, 4)."""
    T_w_c = np.array([planar(*row) @ T_body_cam for row in truth])
    return np.linalg.inv(T_w_c[0]) @ T_w_c


def rendered_frames(
    terrain: str, truth: FloatArray, seed: int = 0
) -> tuple[StereoCalib, FloatArray, Iterator]:
    """The rig's calibration, its body-from-camera transform, and the rendered pairs along ``truth``
    (the exposure noise keyed by the frame index, as a lockstep run keys it by its stamp)."""
    from services.camera.core import frame_meta
    from services.camera.render import StereoRenderer
    from services.camera.world import build_world

    renderer = StereoRenderer(build_world(terrain, seed))
    meta = frame_meta(renderer.rig)
    calib = StereoCalib(meta.fx_px, meta.fy_px, meta.cx_px, meta.cy_px, meta.baseline_m)

    def frames() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for k, (x, y, th) in enumerate(truth):
            yield renderer.render(float(x), float(y), float(th), noise_key=round(k * 50))

    return calib, meta.transform(), frames()


def possible_loops(
    kf_frames: list[int], truth_cam: FloatArray, min_gap: int, loop_log: list[tuple[int, int]]
) -> tuple[int, int]:
    """Loop events (possible, closed). A keyframe could close a loop when, by ground truth, a keyframe at
    least ``min_gap`` keyframes older was within 2 m and 30 degrees of it; a run of such keyframes (gaps of
    at most 2 keyframes) is one possible loop, closed when a loop was accepted at one of them."""
    pos = truth_cam[kf_frames, :3, 3]
    fwd = truth_cam[kf_frames, :3, 2]
    possible = []
    for i in range(len(kf_frames)):
        j = np.arange(max(0, i - min_gap + 1))
        if len(j) == 0:
            continue
        near = np.linalg.norm(pos[j] - pos[i], axis=1) < 2.0
        same = fwd[j] @ fwd[i] > math.cos(math.radians(30))
        if np.any(near & same):
            possible.append(i)
    events: list[list[int]] = []
    for i in possible:
        if events and i - events[-1][-1] <= 3:
            events[-1].append(i)
        else:
            events.append([i])
    closed_frames = {a for a, _ in loop_log}
    closed = sum(1 for ev in events if any(kf_frames[i] in closed_frames for i in ev))
    return len(events), closed


def false_loops(loop_log: list[tuple[int, int]], truth_cam: FloatArray) -> int:
    bad = 0
    for a, b in loop_log:
        d = float(np.linalg.norm(truth_cam[a, :3, 3] - truth_cam[b, :3, 3]))
        ang = math.degrees(math.acos(float(np.clip(truth_cam[a, :3, 2] @ truth_cam[b, :3, 2], -1, 1))))
        bad += d > 3.0 or ang > 45.0
    return bad


def evaluate(
    calib: StereoCalib,
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    truth_cam: FloatArray,
    params: SlamParams | None = None,
    stereo: StereoParams = CAMERA_PARAMS,
    *,
    baseline: bool = True,
    threaded: bool = False,
    mapping: Mapping = "inline",
    pace_hz: float = 0.0,
) -> dict[str, Any]:
    """Run the SLAM (and, with ``baseline``, the odometry) over the frames; metrics against ``truth_cam``.
    ``mapping="process"`` waits for the mapper's start first; ``pace_hz`` > 0 spaces the SLAM's frames at
    that rate (as the camera does; what the mapper process gets to work in), 0 runs them back to back."""
    cv2.setNumThreads(1)
    params = params or SlamParams()
    slam = StereoSLAM(calib, params, stereo, mapping=mapping, threaded=threaded, timer=time.perf_counter)
    if not slam.wait_mapper(60.0):
        raise RuntimeError("the SLAM's mapper process did not start within 60 s")
    vo = StereoVO(calib, stereo) if baseline else None
    poses, vo_poses, states = [], [], []
    ms = []
    losses = 0
    prev = TrackingState.OK
    period = 1.0 / pace_hz if pace_hz > 0 else 0.0
    t_next = time.perf_counter()
    for left, right in frames:
        if period:
            time.sleep(max(0.0, t_next - time.perf_counter()))
            t_next = max(t_next + period, time.perf_counter() - period)
        t0 = time.perf_counter()
        out = slam.process(left, right)
        ms.append(1000.0 * (time.perf_counter() - t0))
        poses.append(out.pose)
        states.append(out.tracking)
        losses += out.tracking == TrackingState.LOST and prev != TrackingState.LOST
        prev = out.tracking
        if vo is not None:
            vo_poses.append(vo.process(left, right).pose)
    slam.flush()
    slam.close()
    n = len(poses)
    truth_cam = truth_cam[:n]
    est = np.array(poses)
    kfs = slam.keyframes()
    kf_frames = [f for f, _ in kfs]
    kf_poses = np.array([T for _, T in kfs])
    stats = slam.stats()
    events_possible, events_closed = possible_loops(
        kf_frames, truth_cam, params.loop_min_kf_gap, slam.loop_log
    )
    result: dict[str, Any] = {
        "frames": n,
        "path_length_m": path_length(truth_cam),
        "keyframes": len(kfs),
        "keyframe_ape_m": ate_rmse(truth_cam[kf_frames], kf_poses) if len(kfs) >= 3 else float("nan"),
        "odometry_ape_m": ate_rmse(truth_cam, est),
        "rpe_m": rpe(truth_cam, est, 1).rmse_m,
        "end_error_m": float(np.linalg.norm(est[-1, :3, 3] - truth_cam[-1, :3, 3])),
        "max_error_m": float(np.max(np.linalg.norm(est[:, :3, 3] - truth_cam[:, :3, 3], axis=1))),
        "loops_closed": slam.loops,
        "loop_events_possible": events_possible,
        "loop_events_closed": events_closed,
        "false_loops": false_loops(slam.loop_log, truth_cam),
        "loop_frames": slam.loop_log,
        "loop_agreement": slam.loop_agreement,
        "tracking_losses": int(losses),
        "tracking": {s.value.lower(): int(sum(1 for x in states if x == s)) for s in TrackingState},
        "process_ms_median": float(np.median(ms)),
        "process_ms_p95": float(np.percentile(ms, 95)),
        "stats": stats,
    }
    result["_trajectories"] = {
        "truth": truth_cam,
        "slam": est,
        "kf_frames": np.array(kf_frames),
        "kf": kf_poses,
    }
    if vo is not None:
        vo_est = np.array(vo_poses)
        result["_trajectories"]["vo"] = vo_est
        result["vo"] = {
            "odometry_ape_m": ate_rmse(truth_cam, vo_est),
            "rpe_m": rpe(truth_cam, vo_est, 1).rmse_m,
            "end_error_m": float(np.linalg.norm(vo_est[-1, :3, 3] - truth_cam[-1, :3, 3])),
            "max_error_m": float(np.max(np.linalg.norm(vo_est[:, :3, 3] - truth_cam[:, :3, 3], axis=1))),
        }
    return result


def evaluate_rendered(
    terrain: str,
    truth: FloatArray,
    params: SlamParams | None = None,
    *,
    seed: int = 0,
    baseline: bool = True,
    threaded: bool = False,
    mapping: Mapping = "inline",
    pace_hz: float = 0.0,
) -> dict[str, Any]:
    """The SLAM on ``truth`` (N, 3: x_m, y_m, theta_rad at 20 Hz) rendered in the terrain's world."""
    calib, T_bc, frames = rendered_frames(terrain, truth, seed)
    result = evaluate(
        calib,
        frames,
        camera_truth(truth, T_bc),
        params,
        baseline=baseline,
        threaded=threaded,
        mapping=mapping,
        pace_hz=pace_hz,
    )
    result["terrain"] = terrain
    return result


def circle_path(radius_m: float = 2.5, v_mps: float = 1.0, extra_frames: int = 60) -> FloatArray:
    """A revisit: a circle from the origin back to the start pose at 20 Hz, then ``extra_frames`` more."""
    dt, w = 0.05, v_mps / radius_m
    n = int(2 * math.pi * radius_m / v_mps / dt) + extra_frames
    x = y = th = 0.0
    out = []
    for _ in range(n):
        out.append((x, y, th))
        th += w * dt
        x += v_mps * math.cos(th) * dt
        y += v_mps * math.sin(th) * dt
    return np.array(out)


def evaluate_kitti(
    data: Path = KITTI, params: SlamParams | None = None, baseline: bool = True
) -> dict[str, Any]:
    """The SLAM on a KITTI-format excerpt with the reference front end (ORB-SLAM3's KITTI settings)."""
    calib = StereoCalib.from_kitti(data / "calib.txt")
    truth = load_kitti_poses(data / "poses.txt")
    names = sorted((data / "image_l").glob("*.png"))

    def frames() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for path in names:
            yield read_gray(path), read_gray(data / "image_r" / path.name)

    truth_cam = np.linalg.inv(truth[0]) @ truth
    return evaluate(calib, frames(), truth_cam, params, StereoParams(), baseline=baseline)


def _pin(cpu: int | None) -> None:
    """Pin the calling thread (and the threads and processes it starts from now on) to one CPU."""
    import os

    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})


def _bench_mode(
    mapping: Mapping,
    calib: StereoCalib,
    images: list[tuple[np.ndarray, np.ndarray]],
    truth_cam: FloatArray,
    *,
    pace_hz: float,
    cpus: tuple[int | None, int | None],
    params: SlamParams,
    capture: list[Any] | None = None,
) -> dict[str, Any]:
    """One mapping mode over the pre-rendered frames: wall and thread-CPU ms per frame (keyframe frames
    apart), keyframe / odometry APE, the mapper's numbers. ``pace_hz`` > 0 feeds the frames at that rate
    (the camera's), as in real time: the mapper gets the time a frame leaves; 0 feeds them back to back."""
    track_cpu, mapper_cpu = cpus
    _pin(mapper_cpu)  # the mapper process (spawned now) inherits this CPU; tracking is pinned after
    t_start = time.perf_counter()
    slam = StereoSLAM(calib, params, mapping=mapping, timer=time.perf_counter)
    _pin(track_cpu)
    start_ms = 1000.0 * (time.perf_counter() - t_start)
    ready_s = float("nan")
    if mapping == "process":
        t0 = time.perf_counter()
        if not slam.wait_mapper(60.0):
            raise RuntimeError("the mapper process did not start within 60 s")
        ready_s = time.perf_counter() - t0
    if capture is not None:
        original = slam._ba_problem

        def capture_problem(kf_id: int, original: Any = original) -> Any:
            problem = original(kf_id)
            if problem is not None:
                capture.append(problem)
            return problem

        slam._ba_problem = capture_problem  # type: ignore[method-assign]
    ms, cpu, kf, poses = [], [], [], []
    period = 1.0 / pace_hz if pace_hz > 0 else 0.0
    t_next = time.perf_counter()
    for left, right in images:
        if period:
            time.sleep(max(0.0, t_next - time.perf_counter()))
            t_next = max(t_next + period, time.perf_counter() - period)
        t0, c0 = time.perf_counter(), time.thread_time()
        f = slam.process(left, right)
        ms.append(1000.0 * (time.perf_counter() - t0))
        cpu.append(1000.0 * (time.thread_time() - c0))
        kf.append(f.is_keyframe)
        poses.append(f.pose)
    flushed = slam.flush()
    kfs = slam.keyframes()
    stats = slam.stats()
    slam.close()
    a, c, k = np.array(ms), np.array(cpu), np.array(kf)
    kf_frames = [f for f, _ in kfs]

    def pct(x: np.ndarray, q: float) -> float:
        return float(np.percentile(x, q)) if len(x) else float("nan")

    return {
        "tracking_only_median_ms": pct(a[~k], 50),
        "tracking_only_p95_ms": pct(a[~k], 95),
        "keyframe_median_ms": pct(a[k], 50),
        "keyframe_p95_ms": pct(a[k], 95),
        "all_median_ms": pct(a, 50),
        "all_p95_ms": pct(a, 95),
        "over_50ms_frames": int(np.sum(a > 50.0)),
        "cpu_tracking_only_median_ms": pct(c[~k], 50),
        "cpu_tracking_only_p95_ms": pct(c[~k], 95),
        "cpu_keyframe_median_ms": pct(c[k], 50),
        "cpu_keyframe_p95_ms": pct(c[k], 95),
        "keyframes": int(k.sum()),
        "keyframe_ape_m": ate_rmse(truth_cam[kf_frames], np.array([T for _, T in kfs])),
        "odometry_ape_m": ate_rmse(truth_cam, np.array(poses)),
        "end_error_m": float(np.linalg.norm(poses[-1][:3, 3] - truth_cam[-1, :3, 3])),
        "constructor_ms": start_ms,
        "mapper_ready_s": ready_s,
        "flushed": flushed,
        "stats": stats,
    }


def bench_speed(
    frames: int = 300,
    terrain: str = "asphalt",
    one_core: bool = True,
    *,
    modes: tuple[str, ...] = ("inline", "process"),
    pace_hz: float = 20.0,
    mapper_core: str = "other",
    params: SlamParams | None = None,
    gil: bool = True,
) -> dict[str, Any]:
    """Milliseconds of :meth:`StereoSLAM.process` per frame on a rendered drive (1 m/s with a gentle turn,
    rendered once beforehand, the same frames for every mode), for each ``mapping`` of ``modes``, split into
    frames with and without a new keyframe, with each mode's keyframe and odometry APE on that drive; and
    whether gtsam releases the GIL: the longest pause of a Python loop while a local BA runs in a thread.
    ``one_core`` pins tracking to one CPU (``os.sched_setaffinity``, gtsam's threads included); the mapper
    process goes to another CPU (``mapper_core="other"``, when there is one) or the same (``"same"``)."""
    import os
    import threading

    from services.localization.slam import solve_local_ba

    params = params or SlamParams()
    cv2.setNumThreads(1)
    track_cpu: int | None = None
    mapper_cpu: int | None = None
    if one_core and hasattr(os, "sched_getaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        track_cpu = allowed[0]
        mapper_cpu = allowed[1] if mapper_core == "other" and len(allowed) > 1 else track_cpu
    truth = np.array(
        [
            (1.0 * 0.05 * k * math.cos(0.002 * k), 0.05 * k * math.sin(0.002 * k), 0.004 * k)
            for k in range(frames)
        ]
    )
    calib, T_bc, pairs = rendered_frames(terrain, truth)
    images = list(pairs)
    truth_cam = camera_truth(truth, T_bc)
    out: dict[str, Any] = {
        "frames": frames,
        "pace_hz": pace_hz,
        "tracking_cpu": track_cpu,
        "mapper_cpu": mapper_cpu,
        "mapper_nice": params.mapper_nice,
        "load_average_before": list(os.getloadavg()),
    }
    captured: list[Any] = []
    for mode in modes:
        if mode not in MAPPINGS:
            raise ValueError(f"unknown mapping {mode!r} (known: {', '.join(MAPPINGS)})")
        out[mode] = _bench_mode(
            mode,  # type: ignore[arg-type]
            calib,
            images,
            truth_cam,
            pace_hz=pace_hz,
            cpus=(track_cpu, mapper_cpu),
            params=params,
            capture=captured if mode == "inline" else None,
        )
    out["load_average_after"] = list(os.getloadavg())
    if "inline" in out and "process" in out:
        a, b = out["inline"], out["process"]
        out["process_over_inline"] = {
            key: b[key] / a[key]
            for key in (
                "tracking_only_median_ms",
                "tracking_only_p95_ms",
                "keyframe_median_ms",
                "keyframe_p95_ms",
                "cpu_keyframe_median_ms",
                "cpu_keyframe_p95_ms",
                "keyframe_ape_m",
                "odometry_ape_m",
            )
        }
    if captured and gil:
        _pin(track_cpu)
        pr = max(captured, key=lambda c: len(c.obs_kf))
        args = (calib, pr.poses, pr.fixed, pr.points, pr.obs_kf, pr.obs_pt, pr.meas, pr.sigma, 10)
        t0 = time.perf_counter()
        solve_local_ba(*args)
        alone = 1000.0 * (time.perf_counter() - t0)
        done = threading.Event()

        def work() -> None:
            solve_local_ba(*args)
            done.set()

        thread = threading.Thread(target=work)
        last = time.perf_counter()
        gaps = []
        thread.start()
        while not done.is_set():
            sum(range(1000))
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
        thread.join()
        out["gil"] = {
            "ba_observations": len(pr.obs_kf),
            "ba_alone_ms": alone,
            "longest_main_thread_pause_ms": 1000.0 * max(gaps),
        }
    return out


def bench_table(result: dict[str, Any]) -> str:
    """The bench as a markdown table: one row per mapping mode, then the process / inline ratios."""
    modes = [m for m in MAPPINGS if m in result]
    rows = []
    for m in modes:
        r, st = result[m], result[m]["stats"]
        rows.append(
            [
                m,
                r["tracking_only_median_ms"],
                r["tracking_only_p95_ms"],
                r["keyframe_median_ms"],
                r["keyframe_p95_ms"],
                r["all_p95_ms"],
                r["cpu_keyframe_median_ms"],
                r["cpu_keyframe_p95_ms"],
                r["over_50ms_frames"],
                r["keyframes"],
                st.get("ba_runs", 0),
                st.get("ba_ms_median", float("nan")),
                st.get("ba_latency_frames_median", float("nan")),
                st.get("job_bytes_median", float("nan")),
                st.get("result_bytes_median", float("nan")),
                r["keyframe_ape_m"],
                r["odometry_ape_m"],
            ]
        )
    headers = [
        "mapping",
        "tracking ms median",
        "tracking ms p95",
        "keyframe ms median",
        "keyframe ms p95",
        "all ms p95",
        "keyframe CPU ms median",
        "keyframe CPU ms p95",
        "frames > 50 ms",
        "keyframes",
        "BA applied",
        "BA ms median",
        "BA latency frames median",
        "job bytes median",
        "result bytes median",
        "keyframe APE m",
        "odometry APE m",
    ]
    text = markdown_table(headers, rows)
    ratios = result.get("process_over_inline")
    if ratios:
        text += "\n\nprocess / inline: " + ", ".join(f"{k} {v:.3g}" for k, v in ratios.items())
    la = (
        [round(v, 2) for v in result["load_average_before"]],
        [round(v, 2) for v in result["load_average_after"]],
    )
    text += (
        f"\n\n{result['frames']} frames at {result['pace_hz']:g} Hz, tracking on CPU "
        f"{result['tracking_cpu']}, mapper on CPU {result['mapper_cpu']} (nice {result['mapper_nice']}); "
        f"load average before {la[0]}, after {la[1]}"
    )
    if "gil" in result:
        g = result["gil"]
        text += (
            f"\ngtsam and the GIL: a BA of {g['ba_observations']} observations takes "
            f"{g['ba_alone_ms']:.1f} ms alone, pauses the main thread "
            f"{g['longest_main_thread_pause_ms']:.1f} ms from a thread"
        )
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("rendered")
    r.add_argument("--terrain", default="asphalt")
    r.add_argument("--truth", type=Path, required=True, help="a recorded robot.jsonl with truth lines")
    r.add_argument("--frames", type=int, default=0, help="first N frames (0: all)")
    r.add_argument("--no-baseline", action="store_true")
    r.add_argument("--threaded", action="store_true")
    r.add_argument("--mapping", choices=MAPPINGS, default="inline", help="where local mapping runs")
    r.add_argument("--pace-hz", type=float, default=0.0, help="SLAM frames at this rate (0: back to back)")
    r.add_argument("--save", type=Path, help="trajectories (truth, slam, vo, keyframes) to this .npz")
    sub.add_parser("kitti")
    c = sub.add_parser("circle")
    c.add_argument("--terrain", default="asphalt")
    c.add_argument("--radius", type=float, default=2.5)
    c.add_argument("--mapping", choices=MAPPINGS, default="inline", help="where local mapping runs")
    c.add_argument("--pace-hz", type=float, default=0.0, help="SLAM frames at this rate (0: back to back)")
    b = sub.add_parser("bench", help="ms per frame and APE of each mapping mode on the same rendered frames")
    b.add_argument("--frames", type=int, default=300)
    b.add_argument("--modes", default="inline,process", help=f"comma-separated, of {', '.join(MAPPINGS)}")
    b.add_argument("--pace-hz", type=float, default=20.0, help="feed frames at this rate (0: back to back)")
    b.add_argument(
        "--mapper-core", choices=["other", "same"], default="other", help="the mapper's CPU beside tracking's"
    )
    b.add_argument("--mapper-nice", type=int, default=SlamParams().mapper_nice)
    b.add_argument("--no-gil", action="store_true", help="skip the GIL measurement")
    b.add_argument("--json", action="store_true", help="print one JSON object (else a table)")
    s = sub.add_parser("standstill")
    s.add_argument("--frames", type=int, default=1200)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.what == "kitti":
        result = evaluate_kitti()
    elif args.what == "circle":
        result = evaluate_rendered(
            args.terrain, circle_path(args.radius), mapping=args.mapping, pace_hz=args.pace_hz
        )
    elif args.what == "bench":
        result = bench_speed(
            args.frames,
            modes=tuple(m.strip() for m in args.modes.split(",") if m.strip()),
            pace_hz=args.pace_hz,
            mapper_core=args.mapper_core,
            params=SlamParams(mapper_nice=args.mapper_nice),
            gil=not args.no_gil,
        )
        emit(result, args.json, bench_table(result))
        return
    elif args.what == "standstill":
        result = evaluate_rendered("asphalt", np.zeros((args.frames, 3)), baseline=False)
        result["standstill_drift_max_m"] = result["max_error_m"]
    else:
        truth = load_truth(args.truth)
        if args.frames:
            truth = truth[: args.frames]
        result = evaluate_rendered(
            args.terrain,
            truth,
            baseline=not args.no_baseline,
            threaded=args.threaded,
            mapping=args.mapping,
            pace_hz=args.pace_hz,
        )
        if args.save:
            np.savez_compressed(args.save, **result["_trajectories"])
    result.pop("_trajectories", None)
    log.info("result %s", json.dumps(result, default=str))


if __name__ == "__main__":
    main()
