"""Stereo localization on rendered frames: a straight drive and a turn in place stay near ground truth, a
robot at rest does not drift, a blacked-out camera is lost tracking (never a valid pose)."""

from __future__ import annotations

import math
from functools import cache

import cv2
import numpy as np
import pytest

from services.camera.core import frame_meta
from services.camera.faults import CameraFaults
from services.camera.render import StereoRenderer
from services.camera.world import build_world
from services.localization.vision import VisionLocalizer, planar_pose, planar_transform
from shared.faults import ActiveFault
from shared.messages import Fault, FaultKind, TrackingState
from shared.params import load_params

DT = 0.05


@cache
def renderer(terrain: str) -> StereoRenderer:
    cv2.setNumThreads(1)
    return StereoRenderer(build_world(terrain, 0))


def drive(terrain: str, frames: int, v: float, w: float, fault_from: int | None = None):
    """Render a constant-(v, w) drive from the origin; the localizer's estimates and the truth per frame."""
    r = renderer(terrain)
    meta0 = frame_meta(r.rig)
    loc = VisionLocalizer(load_params("paper").localization, 0)
    faults = CameraFaults((r.rig.height_px, r.rig.width_px))
    blackout = ActiveFault(Fault(stamp_s=0.0, fault_id="b", kind=FaultKind.CAMERA_BLACKOUT), 0.0)
    x = y = th = 0.0
    out = []
    for k in range(frames):
        left, right = r.render(x, y, th, noise_key=k)
        if fault_from is not None and k >= fault_from:
            left, right = faults.apply([blackout], (left, right))
        meta = meta0.model_copy(update={"stamp_s": k * DT, "seq": k})
        out.append(((x, y, th), loc.process(meta, left, right, [])))
        th += w * DT
        x += v * math.cos(th) * DT
        y += v * math.sin(th) * DT
    return out


@pytest.mark.parametrize("terrain", ["asphalt", "soft"])
def test_straight_drive_tracks_within_2_percent(terrain: str) -> None:
    got = drive(terrain, 120, 0.25, 0.0)  # 6 s, 1.5 m
    assert all(e.tracking == TrackingState.OK and e.valid for _, e in got)
    (x, y, _), est = got[-1]
    err = math.hypot(est.x_m - x, est.y_m - y)
    assert err <= 0.02 * 1.5 + 0.01, f"{terrain}: {err:.3f} m off after 1.5 m"


def test_turn_in_place_keeps_heading_and_position() -> None:
    got = drive("asphalt", 120, 0.0, 0.13)  # 6 s, 0.78 rad
    (x, y, th), est = got[-1]
    lag = 0.13 * 0.05  # the paper's low-pass, tau 0.05 s
    assert abs(est.theta_rad - th) <= 0.01 + lag, f"heading {est.theta_rad:.4f} against {th:.4f}"
    assert math.hypot(est.x_m - x, est.y_m - y) <= 0.03


def test_standstill_does_not_drift() -> None:
    got = drive("asphalt", 100, 0.0, 0.0)  # 5 s at rest: one keyframe, no accumulation
    xs = np.array([[e.x_m, e.y_m] for _, e in got])
    assert np.max(np.linalg.norm(xs - xs[0], axis=1)) <= 0.005


def test_blackout_is_lost_tracking_never_a_valid_pose() -> None:
    got = drive("asphalt", 20, 0.2, 0.0, fault_from=8)
    after = [e for _, e in got[8:]]
    assert all(not e.valid for e in after)
    assert after[-1].tracking == TrackingState.LOST, "lost after the odometry's lost_after frames"


def test_mounting_transform_round_trip() -> None:
    T = planar_transform(1.5, -2.0, 0.7)
    assert planar_pose(T) == pytest.approx((1.5, -2.0, 0.7))
