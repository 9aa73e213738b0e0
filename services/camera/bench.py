"""Renderer and frame-codec speed of the simulated camera (``goalreach bench camera``).

Renders ``frames`` stereo pairs along the terrain's field sequence of the paper (turns in place and
straight drives through every goal, as the robot sees the site), single-threaded (``cv2.setNumThreads(1)``:
the budget is one core), ``repeats`` times; reports the median of the per-repeat medians and the p95 over
all pairs, because the machines this runs on are shared and noisy, in wall time and in the rendering
thread's CPU time (what one core spends even when other processes make it wait). Then times the
lossless codecs the frame message could use (:mod:`shared.frames` says which was chosen and why) on the
rendered pairs, and writes one pair side by side as a PNG.
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.camera.core import frame_meta
from services.camera.render import StereoRenderer
from services.camera.rig import StereoRig
from services.camera.world import build_world
from services.experiments.sequences import FIELD
from shared import frames


def field_path(terrain: str, n: int) -> list[tuple[float, float, float]]:
    """``n`` poses (x, y, theta) spread over the field sequence of ``terrain``: turn to each goal, drive."""
    seq = FIELD[terrain]
    x, y, theta = 0.0, 0.0, math.pi / 2.0
    legs: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = []
    for gx, gy in (*seq.goals, seq.safe_site):
        heading = math.atan2(gy - y, gx - x)
        turn = (heading - theta + math.pi) % (2 * math.pi) - math.pi
        legs.append(((x, y, theta), (x, y, theta + turn)))
        legs.append(((x, y, theta + turn), (gx, gy, theta + turn)))
        x, y, theta = gx, gy, theta + turn
    # One metre of driving weighs as much as one radian of turning.
    costs = np.array([math.hypot(b[0] - a[0], b[1] - a[1]) + abs(b[2] - a[2]) for a, b in legs])
    edges = np.concatenate([[0.0], np.cumsum(costs)])
    poses = []
    for s in np.linspace(0.0, edges[-1], n, endpoint=False):
        i = int(np.searchsorted(edges, s, side="right") - 1)
        a, b = legs[i]
        f = (s - edges[i]) / costs[i] if costs[i] > 0 else 0.0
        poses.append(tuple(float(a[k] + f * (b[k] - a[k])) for k in range(3)))
    return poses  # type: ignore[return-value]


def _codecs() -> dict[
    str, tuple[Callable[[np.ndarray], bytes], Callable[[bytes, tuple[int, int]], np.ndarray]]
]:
    def png(level: int) -> Callable[[np.ndarray], bytes]:
        return lambda img: cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].tobytes()

    def png_decode(b: bytes, shape: tuple[int, int]) -> np.ndarray:
        img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError("PNG does not decode")
        return np.asarray(img)

    def zlib_decode(b: bytes, shape: tuple[int, int]) -> np.ndarray:
        return np.frombuffer(zlib.decompress(b), np.uint8).reshape(shape)

    out = {
        "raw": (lambda img: img.tobytes(), lambda b, shape: np.frombuffer(b, np.uint8).reshape(shape)),
        "zlib1": (lambda img: zlib.compress(img.tobytes(), 1), zlib_decode),
        "zlib6": (lambda img: zlib.compress(img.tobytes(), 6), zlib_decode),
        "png1": (png(1), png_decode),
        "png3": (png(3), png_decode),
    }
    try:  # measured when installed; not a dependency (it saves 3 % of the bytes: shared/frames.py)
        import lz4.frame as lz4f  # type: ignore[import-not-found, unused-ignore]

        out["lz4"] = (
            lambda img: lz4f.compress(img.tobytes()),
            lambda b, shape: np.frombuffer(lz4f.decompress(b), np.uint8).reshape(shape),
        )
    except ImportError:
        pass
    return out


def bench_codecs(pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[dict[str, Any]]:
    """Bytes, encode and decode ms per pair of each codec, checking each round-trips bit for bit."""
    rows = []
    for name, (enc, dec) in _codecs().items():
        sizes, t_enc, t_dec = [], [], []
        for pair in pairs:
            n, te, td = 0, 0.0, 0.0
            for img in pair:
                t0 = time.perf_counter()
                blob = enc(img)
                t1 = time.perf_counter()
                back = dec(blob, img.shape)
                t2 = time.perf_counter()
                if not np.array_equal(back, img):
                    raise RuntimeError(f"codec {name} does not round-trip")
                n, te, td = n + len(blob), te + t1 - t0, td + t2 - t1
            sizes.append(n)
            t_enc.append(te)
            t_dec.append(td)
        rows.append(
            {
                "codec": name,
                "bytes_per_pair": float(np.mean(sizes)),
                "encode_ms_per_pair": 1e3 * float(np.median(t_enc)),
                "decode_ms_per_pair": 1e3 * float(np.median(t_dec)),
            }
        )
    # The frame message itself (header + metadata + raw pixels), as the camera sends it.
    meta = frame_meta(StereoRig(width_px=pairs[0][0].shape[1], height_px=pairs[0][0].shape[0]))
    t_enc, t_dec = [], []
    for left, right in pairs:
        t0 = time.perf_counter()
        blob = frames.encode(meta, left, right)
        t1 = time.perf_counter()
        frames.decode(blob)
        t_dec.append(time.perf_counter() - t1)
        t_enc.append(t1 - t0)
    rows.append(
        {
            "codec": "frame message (raw)",
            "bytes_per_pair": float(len(blob)),
            "encode_ms_per_pair": 1e3 * float(np.median(t_enc)),
            "decode_ms_per_pair": 1e3 * float(np.median(t_dec)),
        }
    )
    return rows


def bench_camera(terrain: str, frames_n: int, seed: int, repeats: int, out: Path) -> dict[str, Any]:
    """Render timing, codec table and a sample PNG; see the module docstring."""
    if frames_n < 1 or repeats < 1:
        raise ValueError("frames and repeats must be at least 1")
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    world = build_world(terrain, seed)
    t1 = time.perf_counter()
    renderer = StereoRenderer(world, StereoRig(), noise_seed=seed)
    t2 = time.perf_counter()
    poses = field_path(terrain, frames_n)
    medians, all_ms, cpu_medians, all_cpu = [], [], [], []
    for _ in range(repeats):
        ms, cpu = [], []
        for k, (x, y, th) in enumerate(poses):
            s, c = time.perf_counter(), time.thread_time()
            renderer.render(x, y, th, noise_key=k)
            ms.append(1e3 * (time.perf_counter() - s))
            cpu.append(1e3 * (time.thread_time() - c))
        medians.append(float(np.median(ms)))
        cpu_medians.append(float(np.median(cpu)))
        all_ms += ms
        all_cpu += cpu
    sample = [
        renderer.render(x, y, th, noise_key=k)
        for k, (x, y, th) in enumerate(poses[:: max(1, frames_n // 10)])
    ]
    out.mkdir(parents=True, exist_ok=True)
    png = out / f"camera_pair_{terrain}.png"
    cv2.imwrite(str(png), np.hstack(sample[len(sample) // 2]))
    rig = renderer.rig
    return {
        "terrain": terrain,
        "seed": seed,
        "width_px": rig.width_px,
        "height_px": rig.height_px,
        "frames": frames_n,
        "repeats": repeats,
        "threads": 1,
        "ms_per_pair_median": float(np.median(medians)),
        "ms_per_pair_p95": float(np.percentile(all_ms, 95)),
        "ms_per_pair_medians": medians,
        # CPU time of the rendering thread: what one core spends, even when a busy machine makes us wait.
        "cpu_ms_per_pair_median": float(np.median(cpu_medians)),
        "cpu_ms_per_pair_p95": float(np.percentile(all_cpu, 95)),
        "world_build_s": t1 - t0,
        "renderer_init_s": t2 - t1,
        "quads": world.n_quads,
        "objects": len(world.objects),
        "codecs": bench_codecs(sample),
        "sample_png": str(png),
    }
