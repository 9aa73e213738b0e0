"""The vectorized pieces of the stereo front end against plain reference implementations, the sub-pixel
refinement on a known shift, the camera preset, and ``goalreach bench stereo``."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.cli import main as cli_main
from services.localization import stereo as st
from services.localization.bench import Excerpt, resample

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "datasets" / "kitti-stereo-excerpt-1"


def test_window_pairs_match_a_brute_force_search() -> None:
    rng = np.random.default_rng(0)
    for case in range(20):
        train = rng.uniform(0, 640, (300, 2)) * [1.0, 0.75]
        query = rng.uniform(-40, 680, (150, 2))
        half = rng.uniform(1.0, 60.0, 150)
        if case % 5 == 0:
            query[::7] = np.nan  # a point behind the camera projects to nonsense
        iq, it = st._window_pairs(query, half, train)
        got = set(zip(iq.tolist(), it.tolist(), strict=True))
        with np.errstate(invalid="ignore"):
            inside = (np.abs(query[:, None, :] - train[None, :, :]) <= half[:, None, None]).all(axis=2)
        want = set(zip(*np.nonzero(inside), strict=True))
        assert got == {(int(a), int(b)) for a, b in want}, f"case {case}"
        assert np.all(np.diff(iq) >= 0), f"case {case}: query indices must ascend"


def test_best_pairs_pick_the_smallest_distance_then_the_smallest_index() -> None:
    rng = np.random.default_rng(1)
    for case in range(20):
        il = np.sort(rng.integers(0, 40, 400))
        ir = rng.integers(0, 90, 400)
        dist = rng.integers(0, 8, 400)  # many ties
        q, t, d = st._best_pairs(il, ir, dist)
        for i in np.unique(il):
            sel = il == i
            best = min(zip(dist[sel].tolist(), ir[sel].tolist(), strict=True))
            k = int(np.flatnonzero(q == i)[0])
            assert (int(d[k]), int(t[k])) == best, f"case {case}, left {i}"


def test_refinement_recovers_a_known_subpixel_disparity() -> None:
    rng = np.random.default_rng(2)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (120, 400)).astype(np.float32), (0, 0), 1.5)
    calib = st.StereoCalib(300.0, 300.0, 200.0, 60.0, 0.5)
    vo = st.StereoVO(calib)
    for shift in (10.25, 10.5, 10.75):
        # right(x) = left(x + shift): a point at left x sits at x - shift on the right
        m = np.float32([[1, 0, shift], [0, 1, 0]])
        right = cv2.warpAffine(
            texture,
            m,
            (400, 120),
            flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        left8, right8 = np.clip(texture, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)
        uv_l = np.array([[x, y] for x in range(60, 340, 20) for y in range(20, 100, 20)], np.float32)
        uv_r = uv_l - [round(shift), 0]
        xr, _, valid = vo._refine(left8, right8, uv_l, uv_r.astype(np.float32))
        d = uv_l[valid, 0] - xr[valid]
        assert valid.mean() > 0.9, f"shift {shift}: {valid.mean():.2f} refined"
        assert abs(np.median(d) - shift) < 0.05, f"shift {shift}: median disparity {np.median(d):.3f}"


def test_camera_preset_is_cheaper_than_the_reference() -> None:
    ref, cam = st.StereoParams(), st.CAMERA_PARAMS
    assert (ref.n_features, ref.scale_factor, ref.n_levels, ref.fast_threshold, ref.fast_threshold_min) == (
        2000,
        1.2,
        8,
        20,
        7,
    ), "the defaults are ORB-SLAM3's KITTI settings"
    assert cam.n_features < ref.n_features and cam.n_levels < ref.n_levels


def test_timer_fills_every_stage_and_changes_nothing() -> None:
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 1.0)
    calib = st.StereoCalib(300.0, 300.0, 160.0, 120.0, 0.5)
    timed = st.StereoVO(calib, timer=lambda: 0.0)
    plain = st.StereoVO(calib)
    for _ in range(2):
        a, b = timed.process(img, np.roll(img, -8, axis=1)), plain.process(img, np.roll(img, -8, axis=1))
        assert np.array_equal(a.pose, b.pose) and (a.n_stereo, a.tracking) == (b.n_stereo, b.tracking)
    assert set(timed.stage_ms) == set(st.STAGES) and plain.stage_ms == {}


def test_resample_scales_or_shifts_the_intrinsics() -> None:
    calib = st.StereoCalib(700.0, 700.0, 600.0, 180.0, 0.5)
    img = np.zeros((370, 1226), np.uint8)
    ex = Excerpt("x", calib, [(img, img)], np.eye(4)[None])
    small = resample(ex, 613, 185)
    assert small.pairs[0][0].shape == (185, 613)
    assert abs(small.calib.fx - 350.0) < 1e-9 and abs(small.calib.fy - 350.0) < 1e-9
    assert abs(small.calib.cx - 299.75) < 1e-9 and small.calib.baseline_m == 0.5
    cut = resample(ex, 640, 0, crop=True)
    assert cut.pairs[0][0].shape == (370, 640) and cut.calib.cx == 600.0 - 293 and cut.calib.fx == 700.0
    with pytest.raises(ValueError, match="cannot crop"):
        resample(ex, 2000, 0, crop=True)


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "calib.txt").is_file(), reason=f"KITTI stereo excerpt not found at {DATA}")
def test_bench_stereo_cli_json(capsys) -> None:
    args = ["bench", "stereo", "--data", str(DATA), "--frames", "4", "--repeats", "1", "--width", "320"]
    assert cli_main([*args, "--height", "0", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1, lines
    result = json.loads(lines[0])
    rows = result["stages"]
    assert {(r["params"], r["size"]) for r in rows} == {
        (p, s) for p in ("reference", "camera") for s in ("1226x370", "320x97")
    }
    for r in rows:
        assert set(r["stage_ms_median"]) == set(st.STAGES) and r["ms_median"] > 0, r
    assert rows[0]["tracked"] == 4, rows[0]
