"""The camera's pure core: a pose in, the delivered stereo-frame payload out (no bus, no clock).

:class:`StereoCamera` renders the pair seen from a ground-truth pose, applies the active camera faults
(:mod:`services.camera.faults`) and packs the result with the rig's calibration into the wire format of
:mod:`shared.frames`. The exposure noise of a frame is keyed by its robot time in milliseconds, so a
lockstep run delivers the same bytes every time.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from services.camera.faults import CameraFaults
from services.camera.render import StereoRenderer
from services.camera.rig import StereoRig, body_from_camera
from shared.faults import ActiveFault
from shared.frames import StereoFrameMeta, encode

# The dashboard's camera view: the left image at this width (a 320 x 240 PNG is 40-80 KB).
PREVIEW_WIDTH_PX = 320


def frame_meta(rig: StereoRig, stamp_s: float = 0.0, seq: int = 0) -> StereoFrameMeta:
    """The metadata of a frame of ``rig``: its intrinsics, baseline and mounting."""
    return StereoFrameMeta(
        stamp_s=stamp_s,
        seq=seq,
        rig_id=rig.rig_id,
        width_px=rig.width_px,
        height_px=rig.height_px,
        fx_px=rig.fx_px,
        fy_px=rig.fy_px,
        cx_px=rig.cx_px,
        cy_px=rig.cy_px,
        baseline_m=rig.baseline_m,
        body_from_camera=body_from_camera(rig).ravel().tolist(),
    )


class StereoCamera:
    """A simulated stereo camera driver: renders, degrades under faults, encodes."""

    def __init__(self, renderer: StereoRenderer) -> None:
        self.renderer = renderer
        self.rig = renderer.rig
        self.faults = CameraFaults((self.rig.height_px, self.rig.width_px))
        self._meta = frame_meta(self.rig)
        self.last_left: np.ndarray | None = None  # the last published left image (for the preview)

    def frame(
        self,
        stamp_s: float,
        seq: int,
        x_m: float,
        y_m: float,
        theta_rad: float,
        active: Sequence[ActiveFault] = (),
        epoch: int = 0,
    ) -> bytes:
        """The payload the camera publishes for the robot at (x, y, theta) at robot time ``stamp_s``."""
        pair = None
        if self.faults.needs_render(active):
            pair = self.renderer.render(x_m, y_m, theta_rad, noise_key=round(stamp_s * 1000.0))
        left, right = self.faults.apply(active, pair)
        self.last_left = left
        return self._encode(stamp_s, seq, left, right, epoch)

    def preview(self, width_px: int = PREVIEW_WIDTH_PX) -> bytes | None:
        """The last left image, downscaled and PNG-encoded: what an operator's dashboard shows."""
        if self.last_left is None:
            return None
        img = self.last_left
        height = round(img.shape[0] * width_px / img.shape[1])
        small = cv2.resize(img, (width_px, height), interpolation=cv2.INTER_AREA)
        ok, png = cv2.imencode(".png", small)
        return bytes(png) if ok else None

    def black_frame(self, stamp_s: float, seq: int, epoch: int = 0) -> bytes:
        """A black pair: what a dead sensor delivers (the node's answer when rendering fails)."""
        black = np.zeros((self.rig.height_px, self.rig.width_px), np.uint8)
        return self._encode(stamp_s, seq, black, black, epoch)

    def _encode(self, stamp_s: float, seq: int, left: np.ndarray, right: np.ndarray, epoch: int = 0) -> bytes:
        # model_copy skips validation: the template was validated; stamp, seq and epoch come validated
        # from Truth.
        meta = self._meta.model_copy(update={"stamp_s": stamp_s, "seq": seq, "epoch": epoch})
        return encode(meta, left, right)
