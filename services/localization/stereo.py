"""Stereo visual odometry core: rectified stereo pairs in, camera-to-world poses out (REFERENCES section 2).

The first real piece of the stereo pipeline the pose stand-in (:mod:`services.localization.core`) stands in
for. Pure: numpy and OpenCV, no bus, no clock, no files. Per frame:

1. ORB features (ORB-SLAM's KITTI settings: 2000 features, scale 1.2, 8 levels, FAST threshold 20 with a
   fall-back to 7 in cells that are too plain) spread over the image by grid bucketing, in both images.
2. Stereo matching on the rectified pair: right candidates within +-2 px rows (scaled with the octave), one
   octave apart at most, disparity in (0, fx]; the best Hamming distance below 75 wins, one-to-one; then an
   11x11 SAD search over +-5 px with a parabola fit for sub-pixel disparity; SAD outliers dropped; depth
   z = fx b / d, kept up to ``max_depth_baselines`` baselines.
3. Tracking: the left descriptors matched to the previous frame's triangulated points (ratio test,
   one-to-one), ``cv2.solvePnPRansac`` with EPnP and a 2 px threshold, Levenberg-Marquardt refinement on the
   inliers; a solution with too few inliers is rejected.

Tracking states follow ORB-SLAM3 (:class:`~shared.messages.TrackingState`): NOT_INITIALIZED until a frame
has enough stereo points (that frame is the world frame), OK, RECENTLY_LOST while fewer than
``lost_after`` consecutive frames fail (the pose is then predicted with the last motion), LOST after that:
the odometry restarts from the next frame with enough stereo points, at the last pose, and counts a reset.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.messages import TrackingState

log = logging.getLogger("goalreach.localization.stereo")

FloatArray = NDArray[np.float64]


class CalibError(ValueError):
    """A calibration file that does not hold the two 3x4 projection matrices of a rectified pair."""


class ImageError(ValueError):
    """A stereo pair that is not two 8-bit grayscale images of the same size."""


@dataclass(frozen=True)
class StereoCalib:
    """Pinhole intrinsics of the rectified left camera and the stereo baseline."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float

    @classmethod
    def from_kitti(cls, path: Path | str) -> StereoCalib:
        """Parse a KITTI ``calib.txt``: lines of 12 numbers (row-major 3x4), P0 left and P1 right first.

        Lines may carry a ``P0:`` style label, as the KITTI odometry files do. The baseline is
        -P1[0,3] / P1[0,0] (P1 = K [I | -b e_x] for a rectified pair).
        """
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise CalibError(f"cannot read calibration {path}: {exc}") from exc
        matrices = []
        for number, line in enumerate(text.splitlines(), start=1):
            fields = line.split()
            if fields and fields[0].endswith(":"):
                fields = fields[1:]
            if not fields:
                continue
            try:
                values = [float(v) for v in fields]
            except ValueError as exc:
                raise CalibError(f"{path}:{number}: not a number in {line.strip()[:60]!r}") from exc
            if len(values) != 12:
                raise CalibError(f"{path}:{number}: {len(values)} numbers, expected 12 (a row-major 3x4 P)")
            matrices.append(np.asarray(values).reshape(3, 4))
        if len(matrices) < 2:
            raise CalibError(
                f"{path}: {len(matrices)} projection matrices, expected P0 (left) and P1 (right)"
            )
        p0, p1 = matrices[0], matrices[1]
        fx, fy, cx, cy = p0[0, 0], p0[1, 1], p0[0, 2], p0[1, 2]
        if fx <= 0 or fy <= 0:
            raise CalibError(f"{path}: focal lengths must be positive, got fx={fx}, fy={fy}")
        if not np.allclose(p0[:, :3], p1[:, :3], rtol=1e-6, atol=1e-6):
            raise CalibError(f"{path}: P0 and P1 have different intrinsics; the pair is not rectified")
        baseline_m = -p1[0, 3] / p1[0, 0]
        if baseline_m <= 0:
            raise CalibError(f"{path}: P1[0,3] = {p1[0, 3]} gives baseline {baseline_m} m; expected > 0")
        return cls(float(fx), float(fy), float(cx), float(cy), float(baseline_m))

    @property
    def camera_matrix(self) -> FloatArray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def bf(self) -> float:
        """fx times baseline, in px m: depth z = bf / disparity."""
        return self.fx * self.baseline_m


@dataclass(frozen=True)
class StereoParams:
    """Settings of :class:`StereoVO`; the defaults are ORB-SLAM's KITTI settings or were measured on the
    KITTI excerpt (see services/localization/README.md)."""

    n_features: int = 2000
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 20
    # Cells with fewer corners than their share are refilled from a second detection at this threshold
    # (ORB-SLAM's iniThFAST / minThFAST); 0 turns the fall-back off.
    fast_threshold_min: int = 7
    # 6 x 20 cells of about 61 x 62 px on a 1226 x 370 image: about 17 features per cell.
    grid_rows: int = 6
    grid_cols: int = 20
    # Rectified pair: a true match lies on the same row; +-2 px at octave 0 absorbs the keypoint's
    # quantization at higher octaves when scaled with the octave's scale.
    row_band_px: float = 2.0
    max_stereo_hamming: int = 75
    # 11x11 SAD over +-5 px, as ORB-SLAM; matches whose SAD exceeds 1.5 x 1.4 x median are dropped.
    sad_half_window: int = 5
    sad_search_px: int = 5
    # Depth error grows as z^2 / bf per px of disparity: at 40 baselines (21 m here, disparity 17.7 px) a
    # 0.5 px disparity error is already a 0.6 m depth error. See the README for the measured sweep.
    max_depth_baselines: float = 60.0
    min_stereo_points: int = 50
    # Tracking: Lowe's ratio between the best and second-best Hamming distance, and an absolute bound.
    ratio: float = 0.8
    max_track_hamming: int = 64
    ransac_reprojection_px: float = 2.0
    ransac_iterations: int = 300
    ransac_confidence: float = 0.999
    min_inliers: int = 30
    # Search radius around the projections with the constant-velocity prediction (0: ratio test only)
    # and in the second, guided pass with the RANSAC pose (0: off); both scaled with the octave.
    motion_radius_px: float = 15.0
    guided_radius_px: float = 4.0
    lost_after: int = 3
    seed: int = 0


@dataclass(frozen=True)
class VoFrame:
    """The odometry's output for one stereo pair."""

    pose: FloatArray  # 4x4 camera-to-world, world = the left camera of the first initialized frame
    tracking: TrackingState
    n_stereo: int
    n_inliers: int
    resets: int


@dataclass(frozen=True)
class _Features:
    uv: NDArray[np.float32]  # (N, 2) pixel coordinates at octave 0
    octave: NDArray[np.int32]
    descriptors: NDArray[np.uint8]  # (N, 32)


@dataclass(frozen=True)
class _StereoPoints:
    """Left features with a stereo match, triangulated in the left camera frame."""

    uv: NDArray[np.float32]
    octave: NDArray[np.int32]
    descriptors: NDArray[np.uint8]
    xyz: NDArray[np.float64]  # (N, 3), metres


class StereoVO:
    """Frame-to-frame stereo visual odometry; one call of :meth:`process` per rectified stereo pair."""

    def __init__(self, calib: StereoCalib, params: StereoParams | None = None) -> None:
        self.calib = calib
        self.params = params or StereoParams()
        p = self.params
        # Over-detect, then bucket: OpenCV's ORB keeps the strongest corners per level and piles them on
        # the textured parts of the image; the grid spreads them as ORB-SLAM's quadtree does.
        self._orb = cv2.ORB.create(
            nfeatures=4 * p.n_features,
            scaleFactor=p.scale_factor,
            nlevels=p.n_levels,
            fastThreshold=p.fast_threshold,
        )
        self._orb_min = (
            cv2.ORB.create(
                nfeatures=4 * p.n_features,
                scaleFactor=p.scale_factor,
                nlevels=p.n_levels,
                fastThreshold=p.fast_threshold_min,
            )
            if p.fast_threshold_min > 0
            else None
        )
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._scales = p.scale_factor ** np.arange(p.n_levels)
        self.pose = np.eye(4)
        self.tracking = TrackingState.NOT_INITIALIZED
        self.resets = 0
        self._reference: _StereoPoints | None = None
        self._reference_pose = np.eye(4)
        # Last frame-to-frame motion T_cur_prev, for the pose while tracking is recently lost.
        self._motion = np.eye(4)
        self._failures = 0
        self._since_reference = 0  # frames since the reference frame, for the motion model
        self._initialized = False

    def process(self, left: np.ndarray, right: np.ndarray) -> VoFrame:
        """Track one rectified stereo pair (8-bit grayscale, same size) and return the current pose."""
        _check_pair(left, right)
        # solvePnPRansac draws its samples from cv2's global RNG: seed it per frame so a frame's result
        # depends on its input only.
        cv2.setRNGSeed(self.params.seed)
        feats_l = self._features(left)
        feats_r = self._features(right)
        points = self._stereo(left, right, feats_l, feats_r)
        n_stereo = len(points.xyz)
        n_inliers = 0

        if self._reference is None:
            self._try_start(points)
        else:
            self._since_reference += 1
            motion, n_inliers = self._track(self._reference, feats_l)
            if motion is not None:
                # PnP gives T_cur_ref (reference camera -> current camera): pose = T_w_ref T_cur_ref^-1.
                self.pose = self._reference_pose @ _inverse(motion)
                self._motion = motion
                self._failures = 0
                self.tracking = TrackingState.OK
                self._set_reference(points)
            else:
                self._failures += 1
                if self._failures < self.params.lost_after:
                    self.tracking = TrackingState.RECENTLY_LOST
                    # Constant-velocity guess; the reference stays the last tracked frame so that a single
                    # bad frame adds no error once tracking comes back.
                    self.pose = self.pose @ _inverse(self._motion)
                    log.debug("tracking failed (%d in a row, %d inliers)", self._failures, n_inliers)
                else:
                    self.tracking = TrackingState.LOST
                    self._reference = None
                    self._motion = np.eye(4)
                    log.info(
                        "tracking lost after %d failed frames; restarting at the last pose", self._failures
                    )
                    self._try_start(points)
        return VoFrame(self.pose.copy(), self.tracking, n_stereo, n_inliers, self.resets)

    def _try_start(self, points: _StereoPoints) -> None:
        """Start (or restart after a loss) the odometry at the current pose from this frame's points."""
        if len(points.xyz) < self.params.min_stereo_points:
            if self._initialized:
                self.tracking = TrackingState.LOST
            return
        if self._initialized:
            self.resets += 1
            self.tracking = TrackingState.LOST
            log.info("odometry restarted (reset %d) with %d stereo points", self.resets, len(points.xyz))
        else:
            self.tracking = TrackingState.OK
            self._initialized = True
        self._failures = 0
        self._set_reference(points)

    def _set_reference(self, points: _StereoPoints) -> None:
        if len(points.xyz) >= self.params.min_stereo_points:
            self._reference = points
            self._reference_pose = self.pose.copy()
            self._since_reference = 0
        # else: keep the older reference, whose points still have a known pose

    def _features(self, image: np.ndarray) -> _Features:
        p = self.params
        keypoints = self._bucket(self._orb.detect(image, None), image.shape)
        if self._orb_min is not None:
            keypoints = self._refill(image, keypoints, self._orb_min)
        keypoints, descriptors = self._orb.compute(image, keypoints)
        if descriptors is None or not keypoints:
            return _Features(np.zeros((0, 2), np.float32), np.zeros(0, np.int32), np.zeros((0, 32), np.uint8))
        uv = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
        octave = np.array([k.octave & 0xFF for k in keypoints], dtype=np.int32)
        return _Features(uv, np.minimum(octave, p.n_levels - 1), np.asarray(descriptors, dtype=np.uint8))

    def _cells(
        self, keypoints: Sequence[cv2.KeyPoint], shape: tuple[int, ...]
    ) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
        """Grid cell index, response and position of each keypoint."""
        p = self.params
        if not keypoints:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2))
        uv = np.array([k.pt for k in keypoints])
        response = np.array([k.response for k in keypoints])
        row = np.clip((uv[:, 1] * p.grid_rows / shape[0]).astype(np.int64), 0, p.grid_rows - 1)
        col = np.clip((uv[:, 0] * p.grid_cols / shape[1]).astype(np.int64), 0, p.grid_cols - 1)
        return row * p.grid_cols + col, response, uv

    def _bucket(self, keypoints: Sequence[cv2.KeyPoint], shape: tuple[int, ...]) -> Sequence[cv2.KeyPoint]:
        """The strongest keypoints of each grid cell (its share of ``n_features``), then the strongest of
        the rest up to ``n_features``. Ties are broken by position, so the choice is deterministic."""
        p = self.params
        cells, response, uv = self._cells(keypoints, shape)
        if len(cells) == 0:
            return []
        cap = int(np.ceil(p.n_features / (p.grid_rows * p.grid_cols)))
        by_cell = np.lexsort((uv[:, 0], uv[:, 1], -response, cells))
        sorted_cells = cells[by_cell]
        starts = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
        rank = np.empty(len(cells), np.int64)
        rank[by_cell] = np.arange(len(cells)) - np.repeat(starts, np.diff(np.r_[starts, len(cells)]))
        order = np.lexsort((uv[:, 0], uv[:, 1], -response))
        first = order[rank[order] < cap]
        rest = order[rank[order] >= cap]
        chosen = np.r_[first, rest[: max(0, p.n_features - len(first))]][: p.n_features]
        return [keypoints[int(i)] for i in chosen]

    def _refill(
        self, image: np.ndarray, keypoints: Sequence[cv2.KeyPoint], orb_min: cv2.ORB
    ) -> Sequence[cv2.KeyPoint]:
        """Cells with less than half their share get the strongest corners of the low-threshold detector
        (ORB-SLAM's minThFAST) instead: sky, road and walls then still contribute some features."""
        p = self.params
        cap = int(np.ceil(p.n_features / (p.grid_rows * p.grid_cols)))
        cells, _, _ = self._cells(keypoints, image.shape)
        counts = np.bincount(cells, minlength=p.grid_rows * p.grid_cols)
        poor = np.flatnonzero(counts < cap // 2)
        if len(poor) == 0:
            return keypoints
        extra = orb_min.detect(image, None)
        extra_cells, response, uv = self._cells(extra, image.shape)
        keep = np.isin(extra_cells, poor)
        order = [int(i) for i in np.lexsort((uv[:, 0], uv[:, 1], -response)) if keep[i]]
        added: dict[int, int] = {}
        poor_set = set(poor.tolist())
        out = [k for k, c in zip(keypoints, cells, strict=True) if int(c) not in poor_set]
        for i in order:
            c = int(extra_cells[i])
            if added.get(c, 0) < cap:
                added[c] = added.get(c, 0) + 1
                out.append(extra[i])
        return out

    def _stereo(self, left: np.ndarray, right: np.ndarray, fl: _Features, fr: _Features) -> _StereoPoints:
        p, calib = self.params, self.calib
        empty = _StereoPoints(
            np.zeros((0, 2), np.float32), np.zeros(0, np.int32), np.zeros((0, 32), np.uint8), np.zeros((0, 3))
        )
        if len(fl.uv) == 0 or len(fr.uv) == 0:
            return empty
        # Candidate pairs by geometry first, Hamming distances for those only.
        band = p.row_band_px * self._scales[fl.octave]
        il, ir = _row_pairs(fl.uv[:, 1], band, fr.uv[:, 1])
        disparity = fl.uv[il, 0] - fr.uv[ir, 0]
        ok = (
            (disparity > 0.0)
            & (disparity <= calib.fx)  # depth of at least one baseline
            & (np.abs(fl.octave[il] - fr.octave[ir]) <= 1)
        )
        il, ir = il[ok], ir[ok]
        if len(il) == 0:
            return empty
        dist = _hamming(fl.descriptors[il], fr.descriptors[ir])
        best_l, best_r, best_d = _best_pairs(il, ir, dist)
        ok = best_d < p.max_stereo_hamming
        best_l, best_r = best_l[ok], best_r[ok]
        # One-to-one: a right feature claimed by several left ones keeps its best left match.
        order = np.lexsort((best_l, best_d[ok]))
        _, first = np.unique(best_r[order], return_index=True)
        keep = np.sort(order[first])
        best_l, best_r = best_l[keep], best_r[keep]

        xr, sad, valid = self._refine(left, right, fl.uv[best_l], fr.uv[best_r])
        best_l, xr, sad = best_l[valid], xr[valid], sad[valid]
        if len(best_l) == 0:
            return empty
        # ORB-SLAM's SAD outlier gate.
        ok = sad <= 1.5 * 1.4 * np.median(sad)
        best_l, xr = best_l[ok], xr[ok]
        uv = fl.uv[best_l].astype(np.float64)
        d = uv[:, 0] - xr
        z_max = p.max_depth_baselines * calib.baseline_m
        ok = (d > 0.0) & (calib.bf / np.maximum(d, 1e-9) <= z_max)
        best_l, uv, d = best_l[ok], uv[ok], d[ok]
        z = calib.bf / d
        xyz = np.column_stack([(uv[:, 0] - calib.cx) * z / calib.fx, (uv[:, 1] - calib.cy) * z / calib.fy, z])
        return _StereoPoints(fl.uv[best_l], fl.octave[best_l], fl.descriptors[best_l], xyz)

    def _refine(
        self, left: np.ndarray, right: np.ndarray, uv_l: NDArray[np.float32], uv_r: NDArray[np.float32]
    ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Sub-pixel right x by 11x11 SAD over +-5 px and a parabola through the best three costs.

        Done on the full-resolution images for every octave (ORB-SLAM uses the octave's image); the patch is
        mean-normalized so a brightness difference between the cameras does not bias the cost.
        """
        p = self.params
        w, r = p.sad_half_window, p.sad_search_px
        h_img, w_img = left.shape
        xl = np.rint(uv_l[:, 0]).astype(np.int64)
        yl = np.rint(uv_l[:, 1]).astype(np.int64)
        xr0 = np.rint(uv_r[:, 0]).astype(np.int64)
        inside = (
            (yl - w >= 0) & (yl + w < h_img) & (xl - w >= 0) & (xl + w < w_img) & (xr0 - w - r - 1 >= 0)
        ) & (xr0 + w + r + 1 < w_img)
        n = len(xl)
        xr = np.zeros(n)
        sad = np.full(n, np.inf)
        if not inside.any():
            return xr, sad, inside
        idx = np.flatnonzero(inside)
        offs = np.arange(-w, w + 1)
        rows = yl[idx, None, None] + offs[None, :, None]  # (k, 2w+1, 1)
        cols_l = xl[idx, None, None] + offs[None, None, :]
        patch_l = left[rows, cols_l].astype(np.float32)
        patch_l -= patch_l.mean(axis=(1, 2), keepdims=True)
        shifts = np.arange(-r - 1, r + 2)  # one extra each side for the parabola at the ends
        cols_r = xr0[idx, None, None, None] + shifts[None, :, None, None] + offs[None, None, None, :]
        patch_r = right[rows[:, None], cols_r].astype(np.float32)  # (k, S, 2w+1, 2w+1)
        patch_r -= patch_r.mean(axis=(2, 3), keepdims=True)
        cost = np.abs(patch_r - patch_l[:, None]).sum(axis=(2, 3))  # (k, S)
        inner = cost[:, 1:-1]
        best = np.argmin(inner, axis=1) + 1
        # A minimum at the edge of the search is no minimum: drop it, as ORB-SLAM does.
        interior = (best > 1) & (best < len(shifts) - 2)
        k = np.arange(len(idx))
        c1, c2, c3 = cost[k, best - 1], cost[k, best], cost[k, best + 1]
        # Equiangular (V) fit rather than ORB-SLAM's parabola: SAD is V-shaped around its minimum and the
        # parabola pulls the estimate towards whole pixels (measured on a left image shifted by 10.25 px:
        # parabola 10.17, V fit 10.25 px; see the README).
        denom = 2.0 * (np.maximum(c1, c3) - c2)
        delta = np.where(denom > 0, (c1 - c3) / np.where(denom > 0, denom, 1.0), 0.0)
        interior &= np.abs(delta) < 1.0
        # The patch was centred on round(x_left); carry the left keypoint's fraction over to the right.
        xr[idx] = xr0[idx] + shifts[best] + delta + (uv_l[idx, 0] - xl[idx])
        sad[idx] = c2
        valid = np.zeros(n, bool)
        valid[idx] = interior
        return xr, sad, valid

    def _track(self, ref: _StereoPoints, cur: _Features) -> tuple[FloatArray | None, int]:
        """T_cur_ref from the reference's points seen in the current left image; None when it fails.

        First with the motion model (ORB-SLAM's TrackWithMotionModel): the reference points projected with
        the last motion, repeated for each frame since the reference, and matched near their projection;
        then, if that fails or there is no motion yet, by descriptor alone with the ratio test.
        """
        p = self.params
        if len(cur.uv) < 4 or len(ref.xyz) < 4:
            return None, 0
        attempts: list[tuple[FloatArray, FloatArray] | None] = []
        if p.motion_radius_px > 0 and not np.array_equal(self._motion, np.eye(4)):
            predicted = np.linalg.matrix_power(self._motion, self._since_reference)
            rvec = cv2.Rodrigues(predicted[:3, :3])[0]
            attempts.append(self._guided(ref, cur, rvec, predicted[:3, 3].reshape(3, 1), p.motion_radius_px))
        attempts.append(None)
        best_inliers = 0
        for matches in attempts:
            obj, img = matches if matches is not None else self._ratio_matches(ref, cur)
            motion, n_inliers = self._solve(ref, cur, obj, img)
            if motion is not None:
                return motion, n_inliers
            best_inliers = max(best_inliers, n_inliers)
        return None, best_inliers

    def _ratio_matches(self, ref: _StereoPoints, cur: _Features) -> tuple[FloatArray, FloatArray]:
        """Correspondences by descriptor: Lowe's ratio test and an absolute bound, one-to-one."""
        p = self.params
        pairs = self._matcher.knnMatch(ref.descriptors, cur.descriptors, k=2)
        qi, ti, dist = [], [], []
        for m in pairs:
            if (
                len(m) == 2
                and m[0].distance < p.max_track_hamming
                and m[0].distance < p.ratio * m[1].distance
            ):
                qi.append(m[0].queryIdx)
                ti.append(m[0].trainIdx)
                dist.append(m[0].distance)
        q, t = _one_to_one(np.array(qi, np.int64), np.array(ti, np.int64), np.array(dist))
        return ref.xyz[q].astype(np.float64), cur.uv[t].astype(np.float64)

    def _solve(
        self, ref: _StereoPoints, cur: _Features, obj: FloatArray, img: FloatArray
    ) -> tuple[FloatArray | None, int]:
        """EPnP in RANSAC at 2 px, then Levenberg-Marquardt on the inliers; None with too few inliers."""
        p = self.params
        if len(obj) < p.min_inliers:
            return None, 0
        k_mat = self.calib.camera_matrix
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj,
            img,
            k_mat,
            None,
            iterationsCount=p.ransac_iterations,
            reprojectionError=p.ransac_reprojection_px,
            confidence=p.ransac_confidence,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < p.min_inliers:
            return None, 0 if inliers is None else len(inliers)
        idx = inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], k_mat, None, rvec, tvec)
        if p.guided_radius_px > 0:
            # The first matching throws away ambiguous but correct matches; with the pose known, search
            # again near each reference point's projection (ORB-SLAM's search by projection).
            obj, img = self._guided(ref, cur, rvec, tvec, p.guided_radius_px)
        # Re-select inliers at the same 2 px and refine, twice: EPnP on a minimal sample is noisier than
        # the gate, so the first inlier set is both incomplete and slightly contaminated.
        for _ in range(2):
            projected, _ = cv2.projectPoints(obj, rvec, tvec, k_mat, None)
            err = np.linalg.norm(projected.reshape(-1, 2) - img, axis=1)
            idx = np.flatnonzero(err < p.ransac_reprojection_px)
            if len(idx) < p.min_inliers:
                return None, len(idx)
            rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], k_mat, None, rvec, tvec)
        motion = np.eye(4)
        motion[:3, :3] = cv2.Rodrigues(rvec)[0]
        motion[:3, 3] = tvec.ravel()
        return motion, len(idx)

    def _guided(
        self, ref: _StereoPoints, cur: _Features, rvec: np.ndarray, tvec: np.ndarray, radius_px: float
    ) -> tuple[FloatArray, FloatArray]:
        """Correspondences from projecting every reference point with a pose: within the radius (scaled
        with the octave), one octave apart at most, best Hamming distance below the tracking bound."""
        p = self.params
        projected, _ = cv2.projectPoints(ref.xyz, rvec, tvec, self.calib.camera_matrix, None)
        projected = projected.reshape(-1, 2)
        in_front = (ref.xyz @ cv2.Rodrigues(rvec)[0][2] + float(tvec.ravel()[2])) > 0
        # A square window, as ORB-SLAM's GetFeaturesInArea; the radius follows the reference's octave.
        radius = radius_px * self._scales[ref.octave]
        iq, it = _row_pairs(projected[:, 1], radius, cur.uv[:, 1].astype(np.float64))
        ok = (
            (np.abs(projected[iq, 0] - cur.uv[it, 0]) <= radius[iq])
            & in_front[iq]
            & (np.abs(ref.octave[iq] - cur.octave[it]) <= 1)
        )
        iq, it = iq[ok], it[ok]
        dist = _hamming(ref.descriptors[iq], cur.descriptors[it])
        q, t, d = _best_pairs(iq, it, dist)
        ok = d < p.max_track_hamming
        q, t = _one_to_one(q[ok], t[ok], d[ok])
        return ref.xyz[q].astype(np.float64), cur.uv[t].astype(np.float64)


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    for name, image in (("left", left), ("right", right)):
        if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.uint8:
            shape = getattr(image, "shape", None)
            dtype = getattr(image, "dtype", type(image).__name__)
            raise ImageError(f"{name} image must be a 2-D uint8 grayscale array, got shape {shape}, {dtype}")
    if left.shape != right.shape:
        raise ImageError(f"left and right images differ in size: {left.shape} and {right.shape}")


def _hamming(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.int64]:
    """Row-wise Hamming distances between two (K, 32) descriptor arrays."""
    x = np.bitwise_xor(np.ascontiguousarray(a), np.ascontiguousarray(b))
    return np.bitwise_count(x).sum(axis=1, dtype=np.int64)


def _row_pairs(
    y_query: np.ndarray, half_height: np.ndarray, y_train: np.ndarray
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """All index pairs (i, j) with |y_query[i] - y_train[j]| <= half_height[i], without an N x M matrix."""
    order = np.argsort(y_train, kind="stable")
    ys = y_train[order]
    lo = np.searchsorted(ys, y_query - half_height, side="left")
    hi = np.searchsorted(ys, y_query + half_height, side="right")
    counts = np.maximum(hi - lo, 0)
    iq = np.repeat(np.arange(len(y_query), dtype=np.int64), counts)
    within = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    it = order[np.repeat(lo, counts) + within].astype(np.int64)
    return iq, it


def _best_pairs(
    il: NDArray[np.int64], ir: NDArray[np.int64], dist: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Per left index, the candidate of smallest distance (ties: the smaller right index)."""
    order = np.lexsort((ir, dist, il))
    il_s = il[order]
    first = np.flatnonzero(np.r_[True, il_s[1:] != il_s[:-1]])
    chosen = order[first]
    return il[chosen], ir[chosen], dist[chosen]


def _one_to_one(
    q: NDArray[np.int64], t: NDArray[np.int64], dist: NDArray[np.float64] | NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Query-train pairs with each train index kept once, for its smallest distance (ties: smaller query)."""
    if len(q) == 0:
        return q, t
    order = np.lexsort((q, dist))
    _, first = np.unique(t[order], return_index=True)
    keep = np.sort(order[first])
    return q[keep], t[keep]


def _inverse(transform: FloatArray) -> FloatArray:
    out = np.eye(4)
    r = transform[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ transform[:3, 3]
    return out
