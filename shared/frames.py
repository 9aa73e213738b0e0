"""The stereo-frame message of the bus contract (topic ``stereo``): typed metadata plus raw pixels.

Wire format (little-endian)::

    magic  b"GRS1"                4 bytes
    meta_len                      uint32
    meta                          meta_len bytes: JSON of :class:`StereoFrameMeta`
    left pixels                   height * width bytes, row-major mono8
    right pixels                  height * width bytes

The metadata is validated like every message of :mod:`shared.messages` (unknown fields and non-finite
numbers are refused) and carries the rig: intrinsics, baseline and the body-from-camera transform of the
left camera, so a consumer needs no hard-coded copy of the calibration.

Pixels are sent raw. ``goalreach bench camera --json`` (its ``codecs``) measured on 20 rendered 640 x 480
pairs of the asphalt field path, sigma 2 exposure noise, one core, a busy 2-core machine (medians)::

    codec    bytes per pair   encode ms/pair   decode ms/pair
    raw          614 400          0.06             0.002 (a view of the payload)
    zlib 1       437 233         10.9              3.5
    zlib 6       439 137         20.3              3.5
    PNG 1        400 296         13.9              6.1
    PNG 3        398 296         18.1              5.9
    lz4          597 241          0.5              0.1   (lz4 4.4.5, not a dependency; the bench adds it
                                                           when it is installed)
    frame        614 760          0.07             0.06  (this module: header + metadata + raw pixels)

Sensor noise makes the low bits incompressible: the best lossless codec saves a third of the bytes for
about as much CPU per pair as rendering it, which the 20 Hz budget on one core has no room for; lz4 is
cheap but saves 3 %. Raw costs 12.3 MB/s at 20 Hz, well within loopback and gigabit links, and decodes
without a copy.
"""

from __future__ import annotations

import struct
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from shared.messages import Epoch, Message

MAGIC = b"GRS1"
_HEAD = struct.Struct("<4sI")
MAX_WIDTH_PX = 4096
MAX_HEIGHT_PX = 4096
MAX_META_BYTES = 16 * 1024

Pixels = Annotated[int, Field(ge=1)]
Matrix4x4 = Annotated[list[float], Field(min_length=16, max_length=16)]


class FrameError(ValueError):
    """A stereo-frame payload that is malformed, truncated, oversized or does not match its metadata."""


class StereoFrameMeta(Message):
    """What a consumer needs to use a rectified stereo pair: when, how big, and the rig's calibration."""

    rig_id: str = Field(min_length=1, max_length=64)
    epoch: Epoch = 0  # the robot session of the truth this frame was taken at (shared.messages)
    width_px: Pixels = Field(le=MAX_WIDTH_PX)
    height_px: Pixels = Field(le=MAX_HEIGHT_PX)
    encoding: Literal["mono8"] = "mono8"
    fx_px: float = Field(gt=0.0)
    fy_px: float = Field(gt=0.0)
    cx_px: float
    cy_px: float
    baseline_m: float = Field(gt=0.0, description="right camera = left shifted by this along camera x")
    body_from_camera: Matrix4x4 = Field(
        description="row-major 4x4 taking left-camera points (x right, y down, z forward) to the body frame "
        "(x forward, y left, z up, origin on the ground under the body centre)"
    )

    @model_validator(mode="after")
    def _check_transform(self) -> StereoFrameMeta:
        T = np.array(self.body_from_camera).reshape(4, 4)
        rigid = np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
        if not rigid or not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
            raise ValueError("body_from_camera must be rigid: an orthonormal rotation and last row 0 0 0 1")
        return self

    @property
    def image_bytes(self) -> int:
        return self.width_px * self.height_px

    def transform(self) -> np.ndarray:
        """``body_from_camera`` as a 4x4 array."""
        return np.array(self.body_from_camera, dtype=float).reshape(4, 4)


def max_frame_bytes(width_px: int = MAX_WIDTH_PX, height_px: int = MAX_HEIGHT_PX) -> int:
    """The largest valid payload for images of at most this size (a subscriber's cap before decoding)."""
    return _HEAD.size + MAX_META_BYTES + 2 * width_px * height_px


def encode(meta: StereoFrameMeta, left: np.ndarray, right: np.ndarray) -> bytes:
    """The wire payload of one pair; FrameError when the images do not match the metadata."""
    shape = (meta.height_px, meta.width_px)
    for name, img in (("left", left), ("right", right)):
        if img.dtype != np.uint8 or img.shape != shape:
            raise FrameError(f"{name} image is {img.dtype} {img.shape}, metadata says uint8 {shape}")
    body = meta.model_dump_json().encode()
    if len(body) > MAX_META_BYTES:
        raise FrameError(f"metadata is {len(body)} bytes, at most {MAX_META_BYTES}")
    return b"".join(
        (
            _HEAD.pack(MAGIC, len(body)),
            body,
            np.ascontiguousarray(left).data,
            np.ascontiguousarray(right).data,
        )
    )


def decode(payload: bytes | bytearray | memoryview) -> tuple[StereoFrameMeta, np.ndarray, np.ndarray]:
    """(meta, left, right) from a payload; FrameError saying what is wrong with a bad one.

    The images are read-only views of ``payload`` (no copy); copy them to keep or modify them.
    """
    view = memoryview(payload)
    if len(view) < _HEAD.size:
        raise FrameError(f"payload of {len(view)} bytes is shorter than the {_HEAD.size}-byte header")
    magic, meta_len = _HEAD.unpack_from(view)
    if magic != MAGIC:
        raise FrameError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if meta_len > MAX_META_BYTES:
        raise FrameError(f"declared metadata of {meta_len} bytes, at most {MAX_META_BYTES}")
    start = _HEAD.size + meta_len
    if len(view) < start:
        raise FrameError(f"truncated: {len(view)} bytes, the metadata alone needs {start}")
    try:
        meta = StereoFrameMeta.model_validate_json(bytes(view[_HEAD.size : start]))
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "<root>"
        raise FrameError(f"invalid metadata at {where}: {first.get('msg', 'invalid')}") from None
    n = meta.image_bytes
    if len(view) != start + 2 * n:
        raise FrameError(
            f"payload is {len(view)} bytes, metadata ({meta.width_px}x{meta.height_px}, two mono8 images) "
            f"needs exactly {start + 2 * n}"
        )
    shape = (meta.height_px, meta.width_px)
    left = np.frombuffer(view, np.uint8, n, start).reshape(shape)
    right = np.frombuffer(view, np.uint8, n, start + n).reshape(shape)
    return meta, left, right
