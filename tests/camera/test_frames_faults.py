"""The stereo-frame codec (bit-exact round trip, clear refusals) and the camera faults."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from services.camera.core import StereoCamera, frame_meta
from services.camera.faults import OCCLUDER_GREY, CameraFaults, occlude
from services.camera.rig import StereoRig, body_from_camera
from shared import frames
from shared.faults import ActiveFault
from shared.frames import FrameError, StereoFrameMeta
from shared.messages import Fault, FaultKind


def pair(seed: int = 0, shape: tuple[int, int] = (480, 640)) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, shape, dtype=np.uint8), rng.integers(0, 256, shape, dtype=np.uint8)


def active(kind: FaultKind, magnitude: float | None = None) -> ActiveFault:
    return ActiveFault(Fault(stamp_s=0.0, fault_id=kind.value, kind=kind, magnitude=magnitude), 0.0)


def test_frame_round_trips_bit_for_bit_with_the_rig() -> None:
    rig = StereoRig()
    meta = frame_meta(rig, stamp_s=12.35, seq=247)
    left, right = pair()
    got_meta, got_l, got_r = frames.decode(frames.encode(meta, left, right))
    assert got_meta == meta and np.array_equal(got_l, left) and np.array_equal(got_r, right)
    assert np.allclose(got_meta.transform(), body_from_camera(rig))
    assert (got_meta.fx_px, got_meta.baseline_m) == (rig.fx_px, rig.baseline_m)
    small = frame_meta(StereoRig(width_px=64, height_px=48))
    sl, sr = pair(1, (48, 64))
    assert np.array_equal(frames.decode(frames.encode(small, sl, sr))[2], sr)


def test_encode_refuses_images_that_do_not_match_the_metadata() -> None:
    meta = frame_meta(StereoRig())
    left, right = pair()
    with pytest.raises(FrameError, match="right image"):
        frames.encode(meta, left, right[:-1])
    with pytest.raises(FrameError, match="left image"):
        frames.encode(meta, left.astype(np.uint16), right)


def raw_payload(meta_json: bytes, pixels: int) -> bytes:
    return struct.pack("<4sI", frames.MAGIC, len(meta_json)) + meta_json + bytes(pixels)


def test_decode_refuses_malformed_truncated_and_oversized_payloads() -> None:
    meta = frame_meta(StereoRig())
    good = frames.encode(meta, *pair())
    doc = json.loads(meta.model_dump_json())
    cases = {
        "shorter than": good[:5],
        "bad magic": b"JUNK" + good[4:],
        "needs exactly": good[:-1],
        "needs exactly ": good + b"\0",
        "declared metadata": struct.pack("<4sI", frames.MAGIC, 10**9) + good[8:],
        "truncated": good[:100],
        "invalid metadata at <root>": struct.pack("<4sI", frames.MAGIC, 5) + b"{nope" + good[8:],
        "width_px": raw_payload(json.dumps({**doc, "width_px": 5000}).encode(), 2 * 5000 * 480),
        "height_px": raw_payload(json.dumps({**doc, "height_px": 0}).encode(), 0),
        "exposure": raw_payload(json.dumps({**doc, "exposure": 1}).encode(), 2 * 640 * 480),
        "fx_px": raw_payload(json.dumps({**doc, "fx_px": -1.0}).encode(), 2 * 640 * 480),
        "body_from_camera": raw_payload(
            json.dumps({**doc, "body_from_camera": [2.0] + doc["body_from_camera"][1:]}).encode(),
            2 * 640 * 480,
        ),
        "encoding": raw_payload(json.dumps({**doc, "encoding": "jpeg"}).encode(), 2 * 640 * 480),
        "finite": raw_payload(
            meta.model_dump_json().replace('"cx_px":319.5', '"cx_px":NaN').encode(), 2 * 640 * 480
        ),
    }
    assert b"NaN" in cases["finite"]
    for what, payload in cases.items():
        with pytest.raises(FrameError) as err:
            frames.decode(payload)
        expected = "cx_px" if what == "finite" else what.strip()
        assert expected in str(err.value), f"{what}: {err.value}"
    assert frames.max_frame_bytes(640, 480) >= len(good)


def test_metadata_model_forbids_unknown_fields_and_non_finite_numbers() -> None:
    doc = json.loads(frame_meta(StereoRig()).model_dump_json())
    with pytest.raises(ValueError):
        StereoFrameMeta.model_validate({**doc, "gain": 2})
    with pytest.raises(ValueError):
        StereoFrameMeta.model_validate({**doc, "baseline_m": float("inf")})


def test_blackout_freeze_and_occlusion_do_what_they_say() -> None:
    faults = CameraFaults((480, 640))
    first, second = pair(0), pair(1)
    assert faults.needs_render([])
    assert faults.apply([], first) is first
    frozen = [active(FaultKind.CAMERA_FREEZE)]
    assert not faults.needs_render(frozen), "a frozen camera repeats without rendering"
    out = faults.apply(frozen, None)
    assert all(np.array_equal(a, b) for a, b in zip(out, first, strict=True)), "freeze repeats the last frame"
    dark = faults.apply([active(FaultKind.CAMERA_BLACKOUT)], None)
    assert all(img.shape == (480, 640) and not img.any() for img in dark)
    half = faults.apply([active(FaultKind.CAMERA_OCCLUSION, 0.25)], second)
    for img, src in zip(half, second, strict=True):
        assert (img[:, :160] == OCCLUDER_GREY).all() and np.array_equal(img[:, 160:], src[:, 160:])
    default = faults.apply([active(FaultKind.CAMERA_OCCLUSION)], second)
    assert (default[0][:, :320] == OCCLUDER_GREY).all() and np.array_equal(
        default[0][:, 320:], second[0][:, 320:]
    )
    # The last delivered frame (occluded) is what a freeze now repeats.
    assert np.array_equal(faults.apply(frozen, None)[0], default[0])
    with pytest.raises(ValueError):
        occlude(second, 1.5)


def test_the_camera_core_packs_faulted_frames_with_fresh_stamps() -> None:
    class FakeRenderer:
        rig = StereoRig()
        calls = 0

        def render(self, x_m: float, y_m: float, theta_rad: float, noise_key: int | None = 0):
            FakeRenderer.calls += 1
            v = np.uint8(noise_key % 251)
            return np.full((480, 640), v, np.uint8), np.full((480, 640), v, np.uint8)

    cam = StereoCamera(FakeRenderer())  # type: ignore[arg-type]
    meta, left, _ = frames.decode(cam.frame(1.0, 20, 0.0, 0.0, 0.0))
    assert (meta.stamp_s, meta.seq) == (1.0, 20) and left[0, 0] == 1000 % 251
    meta, left2, _ = frames.decode(cam.frame(1.05, 21, 0.0, 0.0, 0.0, [active(FaultKind.CAMERA_FREEZE)]))
    assert (meta.stamp_s, meta.seq) == (1.05, 21) and np.array_equal(left2, left)
    assert FakeRenderer.calls == 1, "a frozen frame is not rendered"
    _, black, _ = frames.decode(cam.frame(1.1, 22, 0.0, 0.0, 0.0, [active(FaultKind.CAMERA_BLACKOUT)]))
    assert not black.any()
    _, black, _ = frames.decode(cam.black_frame(1.15, 23))
    assert not black.any()
