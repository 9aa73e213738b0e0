"""Stereo localization: rectified stereo pairs in, the planar robot pose out (paper section 2, front end).

Pure: no bus, no clock. One :meth:`VisionLocalizer.process` per frame of the camera stream:

1. the stereo odometry (:class:`services.localization.stereo.StereoVO`, ORB-SLAM3's stereo front end reduced
   to frame-to-frame tracking) gives the left camera's pose in the frame of the first initialized camera;
2. the mounting transform of the frame's metadata (``body_from_camera``) turns it into the body's motion,
   T_b0_bt = T_bc T_c0_ct T_bc^-1, placed at the configured initial pose (the SLAM frame: the robot's start,
   as ORB-SLAM3's map starts at its first keyframe);
3. the planar pose (x, y, yaw) goes through the paper's first-order low-pass (tau, as the stand-in);
4. the pose faults act on the result exactly as on the stand-in's
   (:class:`services.localization.core.PoseFaults`).

Only a tracked frame (OK) is valid: RECENTLY_LOST (the constant-velocity guess), LOST and NOT_INITIALIZED go
out with ``valid = false`` and their tracking state, and the odometry's reset counter is passed on, so the
supervisor's loss detection sees exactly what the estimator knows. The calibration comes from every frame's
metadata; a change of rig restarts the odometry (and counts a reset).
"""

from __future__ import annotations

import math

import numpy as np

from services.localization.core import PoseEstimate, PoseFaults
from services.localization.stereo import CAMERA_PARAMS, StereoCalib, StereoParams, StereoVO
from shared.faults import ActiveFault
from shared.frames import StereoFrameMeta
from shared.geometry import wrap_pi
from shared.messages import FaultKind, TrackingState
from shared.params import LocalizationParams


def planar_transform(x_m: float, y_m: float, theta_rad: float) -> np.ndarray:
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    T = np.eye(4)
    T[:2, :2] = ((c, -s), (s, c))
    T[0, 3], T[1, 3] = x_m, y_m
    return T


def planar_pose(T: np.ndarray) -> tuple[float, float, float]:
    """x, y and yaw of a body pose (the robot is planar; roll and pitch are dropped)."""
    return float(T[0, 3]), float(T[1, 3]), math.atan2(float(T[1, 0]), float(T[0, 0]))


class VisionLocalizer:
    def __init__(
        self,
        params: LocalizationParams,
        seed: int,
        stereo: StereoParams = CAMERA_PARAMS,
        initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.params = params
        self.stereo = stereo
        self.dt_s = 1.0 / params.rate_hz
        self.alpha = self.dt_s / (params.lowpass_tau_s + self.dt_s)
        self.T_world_b0 = planar_transform(*initial_pose)
        self.injector = PoseFaults(np.random.default_rng([seed, 0x5E7E0]))
        self.vo: StereoVO | None = None
        self._rig: tuple[float, ...] | None = None
        self._T_bc: np.ndarray = np.eye(4)
        self._T_cb: np.ndarray = np.eye(4)
        self.filtered: tuple[float, float, float] | None = None
        self.resets_before = 0  # resets of earlier odometry instances (a new rig)
        self.last: tuple[int, int] = (0, 0)  # stereo points, PnP inliers of the last frame

    def _ensure_vo(self, meta: StereoFrameMeta) -> StereoVO:
        rig = (meta.fx_px, meta.fy_px, meta.cx_px, meta.cy_px, meta.baseline_m, *meta.body_from_camera)
        if self.vo is None or rig != self._rig:
            if self.vo is not None:
                self.resets_before += self.vo.resets + 1
                self.filtered = None
            calib = StereoCalib(meta.fx_px, meta.fy_px, meta.cx_px, meta.cy_px, meta.baseline_m)
            self.vo = StereoVO(calib, self.stereo)
            self._rig = rig
            self._T_bc = meta.transform()
            self._T_cb = np.linalg.inv(self._T_bc)
        return self.vo

    def process(
        self, meta: StereoFrameMeta, left: np.ndarray, right: np.ndarray, faults: list[ActiveFault]
    ) -> PoseEstimate:
        vo = self._ensure_vo(meta)
        frame = vo.process(left, right)
        self.last = (frame.n_stereo, frame.n_inliers)
        T_body = self.T_world_b0 @ self._T_bc @ frame.pose @ self._T_cb
        x, y, theta = planar_pose(T_body)
        resets = self.resets_before + frame.resets
        valid = frame.tracking == TrackingState.OK
        if valid:
            if self.filtered is None:
                self.filtered = (x, y, theta)
            else:
                fx, fy, ft = self.filtered
                a = self.alpha
                self.filtered = (fx + a * (x - fx), fy + a * (y - fy), wrap_pi(ft + a * wrap_pi(theta - ft)))
        held = self.filtered if self.filtered is not None else (x, y, theta)
        out = PoseEstimate(*held, valid=valid, tracking=frame.tracking, resets=resets)
        kinds = {f.fault.kind: f for f in faults}
        if FaultKind.POSE_DROPOUT in kinds:
            out = PoseEstimate(out.x_m, out.y_m, out.theta_rad, False, TrackingState.LOST, resets)
        self.injector.record(meta.stamp_s, out)
        return self.injector.apply(meta.stamp_s, out, kinds)
