"""Camera faults applied to a delivered frame: pure state, no bus, no clock.

| kind | what the camera delivers | magnitude |
|---|---|---|
| camera_blackout | black images (a dead sensor or a lost exposure: every pixel 0) | unused |
| camera_freeze | the last frame delivered before the fault, again and again (a hung driver) | unused |
| camera_occlusion | the left part of both images dark and uniform (mud, a tarpaulin) | covered width |

The covered width is a fraction in (0, 1], 0.5 when the fault gives no magnitude. Frames keep coming
with fresh stamps under every fault, as a real driver's do, so consumers must tell a
bad image from a missing one. Precedence when several are active: blackout over freeze over occlusion.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from shared.faults import ActiveFault
from shared.messages import FaultKind

DEFAULT_OCCLUSION = 0.5
OCCLUDER_GREY = 24  # an out-of-focus surface right at the lens: dark and featureless

Pair = tuple[np.ndarray, np.ndarray]


def blackout(pair: Pair) -> Pair:
    """Black images of the same shape."""
    return np.zeros_like(pair[0]), np.zeros_like(pair[1])


def occlude(pair: Pair, fraction: float) -> Pair:
    """Copies with the leftmost ``fraction`` of the columns covered by the occluder."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"occlusion fraction must be in (0, 1], got {fraction}")
    out = []
    for img in pair:
        covered = img.copy()
        covered[:, : int(round(fraction * img.shape[1]))] = OCCLUDER_GREY
        out.append(covered)
    return out[0], out[1]


@dataclass
class CameraFaults:
    """Turns a rendered pair into the delivered one under the active faults; remembers the last delivery."""

    shape: tuple[int, int]  # (height, width) of each image
    last: Pair | None = None

    @staticmethod
    def kinds(active: Iterable[ActiveFault]) -> set[FaultKind]:
        return {a.fault.kind for a in active}

    def needs_render(self, active: Iterable[ActiveFault]) -> bool:
        """False when the delivered pair does not depend on a fresh rendering (saves the CPU)."""
        kinds = self.kinds(active)
        return not (FaultKind.CAMERA_BLACKOUT in kinds or (FaultKind.CAMERA_FREEZE in kinds and self.last))

    def apply(self, active: Iterable[ActiveFault], pair: Pair | None) -> Pair:
        """The pair the camera delivers; ``pair`` may be None only when :meth:`needs_render` is False."""
        active = list(active)
        kinds = self.kinds(active)
        if FaultKind.CAMERA_BLACKOUT in kinds:
            black = np.zeros(self.shape, np.uint8)
            return black, black.copy()
        if FaultKind.CAMERA_FREEZE in kinds and self.last is not None:
            return self.last
        if pair is None:
            raise ValueError("no fault replaces this frame: a rendered pair is needed")
        out = pair
        for a in active:
            if a.fault.kind == FaultKind.CAMERA_OCCLUSION:
                mag = a.fault.magnitude
                out = occlude(out, min(mag, 1.0) if mag else DEFAULT_OCCLUSION)
        self.last = out  # what the driver holds in its buffer if it hangs next
        return out
