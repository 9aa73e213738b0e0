"""The simulated stereo rig: intrinsics, mounting on the body, noise, and the pinhole projection.

The rig is a rectified pair, as a real stereo driver publishes it after rectification: both cameras share
the intrinsics K, and the right camera is the left one shifted by ``baseline_m`` along the camera x axis.
So a point at depth z has the disparity ``u_left - u_right = fx * baseline / z`` exactly.

Frames
------
- World: planar x, y and z up; the robot's pose (x, y, theta) is that of ``shared.messages.Truth``.
- Body: x forward, y left, z up, origin on the ground under the body centre, yaw theta about z.
- Camera (OpenCV): x right, y down, z forward (the optical axis); the origin is the left camera's centre.

Pixel convention (OpenCV): integer pixel coordinates are pixel centres, so the principal point of a centred
sensor is ``((width - 1) / 2, (height - 1) / 2)``.

| parameter | default | why |
|---|---|---|
| resolution | 640 x 480 px | VGA, the usual stereo-SLAM resolution (ORB-SLAM3's EuRoC is 752 x 480) |
| horizontal field of view | 70 deg (fx = fy = 457.0 px) | 4 mm lens, 1/3" sensor: keeps features in turns |
| baseline | 0.30 m | a vehicle rig (KITTI 0.54 m, ZED 0.12 m): 1 px of disparity at 137 m, 10 px at 13.7 m |
| mounting | 1.0 m ahead of the body centre, 2.0 m up, centred | on the cab roof of a 6 t machine |
| pitch | 12 deg down | the ground from 2.4 m ahead fills the lower image; the horizon stays in view |
| exposure noise | sigma 2.0 grey levels | shot and read noise of a daylight 8-bit exposure |
| frame rate | one pair per truth message (20 Hz robot time) | the paper's 20 Hz localization |
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair on the robot body (see the module table for the values and their reasons)."""

    rig_id: str = "sim-stereo-vga-b30"
    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = 70.0
    baseline_m: float = 0.30
    mount_forward_m: float = 1.0  # body x of the rig centre
    mount_height_m: float = 2.0  # above the ground
    pitch_down_deg: float = 12.0
    noise_sigma_grey: float = 2.0
    near_m: float = 0.05  # nearest depth a surface is drawn at
    far_m: float = 400.0  # beyond it the ground is haze

    fx_px: float = field(init=False)

    def __post_init__(self) -> None:
        if self.width_px < 64 or self.height_px < 48:
            raise ValueError(f"rig resolution {self.width_px}x{self.height_px} is too small")
        if not 10.0 <= self.hfov_deg <= 150.0:
            raise ValueError(f"hfov_deg must be in [10, 150], got {self.hfov_deg}")
        if self.baseline_m <= 0.0 or self.mount_height_m <= 0.0:
            raise ValueError("baseline_m and mount_height_m must be positive")
        object.__setattr__(self, "fx_px", (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0))

    @property
    def fy_px(self) -> float:
        return self.fx_px  # square pixels

    @property
    def cx_px(self) -> float:
        return (self.width_px - 1) / 2.0

    @property
    def cy_px(self) -> float:
        return (self.height_px - 1) / 2.0

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the camera matrix is K everywhere in the literature
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def disparity_px(self, z_m: float | np.ndarray) -> float | np.ndarray:
        """The disparity of a point at depth ``z_m`` in the rectified pair: f b / z."""
        return self.fx_px * self.baseline_m / z_m


def _rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_from_body_rotation(pitch_down_rad: float) -> np.ndarray:
    """R such that ``p_cam = R @ (p_body - t)``: rows are the camera axes written in the body frame.

    Unpitched, camera x = -body y (right), camera y = -body z (down), camera z = body x (forward);
    pitching down tilts the optical axis towards -z and the image's "down" towards the body's rear.
    """
    c, s = math.cos(pitch_down_rad), math.sin(pitch_down_rad)
    return np.array([[0.0, -1.0, 0.0], [-s, 0.0, -c], [c, 0.0, -s]])


def body_from_camera(rig: StereoRig, right: bool = False) -> np.ndarray:
    """4x4 transform taking points in a camera's frame to the body frame (``p_body = T @ p_cam``).

    The left camera sits ``baseline / 2`` left of the centreline, the right one as far right.
    """
    R = camera_from_body_rotation(math.radians(rig.pitch_down_deg))
    lateral = -rig.baseline_m / 2.0 if right else rig.baseline_m / 2.0
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = (rig.mount_forward_m, lateral, rig.mount_height_m)
    return T


def camera_from_world(
    rig: StereoRig, x_m: float, y_m: float, theta_rad: float, right: bool = False
) -> np.ndarray:
    """4x4 transform taking world points into a camera's frame for the robot at (x, y, theta)."""
    world_from_body = np.eye(4)
    world_from_body[:3, :3] = _rot_z(theta_rad)
    world_from_body[:3, 3] = (x_m, y_m, 0.0)
    return np.linalg.inv(world_from_body @ body_from_camera(rig, right))


def project(rig: StereoRig, points_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) camera-frame points to (N, 2) pixel coordinates (u right, v down)."""
    p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
    z = p[:, 2]
    return np.stack([rig.fx_px * p[:, 0] / z + rig.cx_px, rig.fy_px * p[:, 1] / z + rig.cy_px], axis=1)


def pixel_rays(rig: StereoRig) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions (z = 1) through every pixel centre."""
    u = (np.arange(rig.width_px) - rig.cx_px) / rig.fx_px
    v = (np.arange(rig.height_px) - rig.cy_px) / rig.fy_px
    rays = np.empty((rig.height_px, rig.width_px, 3))
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays
