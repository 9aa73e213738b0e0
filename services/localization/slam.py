"""Stereo SLAM back end: keyframes, a local map with bundle adjustment, loop closing, relocalization, maps.

ORB-SLAM3's stereo pipeline (REFERENCES section 2), reduced to what a planar robot on a 20 Hz rectified pair
needs, on top of the odometry's front end (:meth:`StereoVO.observe`: ORB features and stereo points):

1. **Tracking** (every frame): the local map's points (those of the keyframes that saw the last frame's
   points, and the last keyframe's covisible ones) are projected with the constant-velocity prediction and
   matched in a window; EPnP in RANSAC, Levenberg-Marquardt, a guided second pass over the local map with the
   pose. If that fails, descriptor matching (ratio test) against the last keyframe's points. States as the
   odometry: OK, RECENTLY_LOST (constant-velocity guess) for ``lost_after - 1`` frames, then LOST.
2. **Keyframes**: ORB-SLAM3's stereo rule (tracked inliers below 75 % of the reference keyframe's well-seen
   points, or fewer than 100 tracked close points with more than 70 untracked), plus the odometry's motion
   bounds. A keyframe keeps its stereo measurements (u_L, u_R, v) and makes new map points of its unmatched
   stereo points.
3. **Local mapping** (at each keyframe): map point culling (found in < 25 % of the frames that should see
   it; ORB-SLAM's second rule, seen by one keyframe only, is off by default: measured), then a local bundle
   adjustment with gtsam: ``GenericStereoFactor3D`` per stereo observation (sigma 1 px x 1.2^octave, Huber at
   sqrt(7.815), ORB-SLAM's 3-DoF chi-square gate), the current keyframe and its covisible ones free, the
   other keyframes that see those points (and the map's first keyframe) fixed, Levenberg-Marquardt; then
   observations beyond the gate are dropped.
4. **Loop closing** (at each keyframe): bag-of-words candidates among earlier, non-covisible keyframes
   (:mod:`services.localization.slam_vocab`), geometric verification (descriptor matches against the
   candidate's local map, EPnP RANSAC, a guided pass, at least ``loop_min_inliers``), ``loop_consistency``
   consecutive keyframes verified against the same place; then a pose graph over the map's keyframes in gtsam
   (``BetweenFactorPose3``: consecutive and covisibility edges from the current estimates, the loop edge from
   the verified pose; the map's first and the loop's keyframe fixed), map points moved with their reference
   keyframe, and the loop's matched points fused.
5. **Relocalization and maps**: once LOST, each frame is relocalized against all keyframes of all maps (bag
   of words + the same verification). After ``relocalize_frames`` frames without success a new map starts
   at the last pose (one more reset); its keyframes are checked against the other maps' and an overlap merges
   it into the older map (the older id survives). Loop closures, relocalizations and merges move the pose:
   each is announced (``SlamFrame.corrections`` and ``correction``, T_new_old applied to the pose); the
   small moves of local bundle adjustment are not.

Where local mapping runs (``mapping``):

- ``"inline"`` (the default): local mapping and loop closing inside :meth:`StereoSLAM.process` at keyframes;
  deterministic (bit-identical output for the same frames): lockstep runs and tests.
- ``"process"``: the real-time path. Culling, loop detection and loop closing stay in the frame; the local
  BA goes to a mapper process (:mod:`services.localization.slam_mapper`): at a keyframe the window's poses,
  points and observations are sent (or, while the mapper is busy or starting, the newest keyframe waits for
  it: one BA in flight at most), and its result is applied at the start of the first frame after it arrived,
  without waiting. A result computed before a loop closure or merge moved its map is dropped. Fail closed:
  a mapper that exits, does not start within ``mapper_start_frames`` or does not answer within
  ``mapper_timeout_frames`` frames is logged, counted (``mapper_failures``) and killed; tracking goes on
  against the map without local BA.
- ``"thread"`` (``threaded=True``): a background thread; gtsam does not release the GIL during
  optimisation (measured: see the localization README), so the thread does not take the bundle adjustment
  off tracking's critical path in CPython.

Pure: numpy, OpenCV and gtsam; no bus, no clock (``timer`` is for benches; the waits of
:meth:`StereoSLAM.flush` and :meth:`StereoSLAM.wait_mapper`, for benches and tests, have wall-clock timeouts),
no files except :meth:`StereoSLAM.save` and ``map_file``; with ``mapping="process"`` one child process, which
:meth:`StereoSLAM.close` stops.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import cv2
import gtsam
import numpy as np
from numpy.typing import NDArray

from services.localization.slam_mapper import CHI2_STEREO, ProcessMapper, decode_result, encode_job
from services.localization.slam_vocab import Vocabulary, score
from services.localization.stereo import (
    CAMERA_PARAMS,
    StereoCalib,
    StereoParams,
    StereoVO,
    _best_pairs,
    _Features,
    _hamming,
    _inverse,
    _one_to_one,
    _StereoPoints,
    _window_pairs,
)
from shared.messages import TrackingState

log = logging.getLogger("goalreach.localization.slam")

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MAP_FORMAT = 1
Mapping = Literal["inline", "thread", "process"]
MAPPINGS: tuple[str, ...] = get_args(Mapping)


class MapFileError(ValueError):
    """A map file that cannot be read, or was built with another vocabulary or format."""


@dataclass(frozen=True)
class SlamParams:
    """Settings of :class:`StereoSLAM`: ORB-SLAM3's values where it has one, else measured (README)."""

    # Tracking (the odometry's measured values: 15 px motion window, 4 px guided pass, 2 px RANSAC).
    motion_radius_px: float = 15.0
    guided_radius_px: float = 4.0
    max_track_hamming: int = 64
    ratio: float = 0.8
    ransac_px: float = 2.0
    ransac_iterations: int = 300
    min_inliers: int = 30
    lost_after: int = 3
    # Local map: keyframes that saw the last frame's points (ORB-SLAM's K1), at most this many.
    local_keyframes: int = 10
    # Keyframes (ORB-SLAM3 NeedNewKeyFrame, stereo): thRefRatio 0.75 (0.4 while the map has one keyframe),
    # bNeedToInsertClose with 100 tracked / 70 untracked close points; plus the odometry's motion bounds.
    kf_ref_ratio: float = 0.75
    kf_close_tracked: int = 100
    kf_close_untracked: int = 70
    kf_max_translation_m: float = 1.0
    kf_max_rotation_rad: float = 0.15
    # Local BA: the current keyframe and its covisible ones up to this many (ORB-SLAM: all covisible).
    ba_window: int = 10
    ba_iterations: int = 10
    pixel_sigma: float = 1.0
    min_covisible: int = 15  # ORB-SLAM's covisibility graph threshold (shared points)
    cull_found_ratio: float = 0.25
    # ORB-SLAM culls a point seen by fewer keyframes than this two keyframes after its creation (stereo:
    # 3 observations counting a stereo one twice, i.e. 2 keyframes); 1 culls by the found ratio only.
    # Measured on the whole asphalt field run: ORB-SLAM's 2 culls 78 % of the points (the ground's features
    # change fast as the camera passes over them) and leaves the BA few constraints: odometry APE 0.043 m,
    # end 0.195 m; with 1: 0.028 m, end 0.115 m (README).
    cull_min_keyframes: int = 1
    # Loop closing and relocalization.
    loop_min_kf_gap: int = 20  # candidates at least this many keyframes older than the query
    loop_min_score: float = 0.05  # absolute floor of the bag-of-words score
    loop_candidates: int = 3  # ORB-SLAM3 verifies the best 3
    loop_ratio: float = 0.75  # SearchByBoW's ratio test
    loop_max_hamming: int = 50  # ORB-SLAM's TH_LOW
    loop_min_inliers: int = 50  # ORB-SLAM3: 50 matches after the guided search
    verify_min_matches: int = 15  # ORB-SLAM's relocalization: 15 bag-of-words matches, 10 PnP inliers
    verify_ransac_inliers: int = 10
    verify_radius_px: float = 10.0  # its first search by projection
    # ORB-SLAM3 asks for 3 consecutive verified keyframes; 2 here: a robot that comes back to its start
    # and stops there makes only a few keyframes at the old place (README: no false closure in any run).
    loop_consistency: int = 2
    # ORB-SLAM3's verification in the covisibility window (its paper, section VI-A, step 5): a loop verified
    # at a keyframe is checked at once at up to this many of its covisible keyframes (most shared points
    # first, all newer than the candidate by loop_min_kf_gap); each that verifies against the same candidate
    # with the same correction counts towards loop_consistency, so a robot that parks at the old place (no
    # later keyframe comes) still closes its loop, without waiting for keyframes in time. "The same": the
    # query's pose corrected by the covisible keyframe's own verified transform lies within loop_agree_m
    # and loop_agree_rad of its verified pose (the two corrections differ by the drift between two
    # neighbouring keyframes and PnP noise, millimetres; a false match agrees with another by chance only).
    loop_covisible_checks: int = 3
    loop_agree_m: float = 0.05
    loop_agree_rad: float = 0.02
    essential_min_shared: int = 100  # ORB-SLAM's essential-graph covisibility edges
    relocalize_frames: int = 60  # ORB-SLAM3: 3 s of relocalization attempts after a loss, at 20 Hz
    reloc_candidates: int = 5
    min_stereo_points: int = 50
    seed: int = 0
    # The mapper process (mapping="process"): given up when it has not said hello this many frames after
    # the start (10 s at 20 Hz; a spawn start with gtsam's import takes 0.5-3 s), or has not answered a BA
    # within this many frames (5 s at 20 Hz; measured: up to 61 frames for a mapper at nice 10 on the
    # shared machine under load 9, so a starved mapper is not taken for a hung one; a hung one costs only
    # the BA meanwhile); its nice value (lower priority than tracking: on a shared core tracking preempts it).
    mapper_start_frames: int = 200
    mapper_timeout_frames: int = 100
    mapper_nice: int = 10


@dataclass(frozen=True)
class SlamFrame:
    """The SLAM's output for one stereo pair."""

    pose: FloatArray  # 4x4 camera-to-map of the left camera (map = first camera of map 0)
    tracking: TrackingState
    n_stereo: int
    n_inliers: int
    resets: int  # times a new map had to be started (relocalizations not counted)
    map_id: int
    corrections: int  # announced corrections so far: loop closures, relocalizations, map merges
    correction: FloatArray  # 4x4 T_new_old of the last announced correction (identity if none)
    is_keyframe: bool
    loops: int


@dataclass
class _Keyframe:
    id: int
    frame: int
    map_id: int
    pose: FloatArray  # T_map_cam
    uv: FloatArray  # (n, 2) left pixel
    ur: FloatArray  # (n,) right x
    octave: NDArray[np.int32]
    words: NDArray[np.uint64]  # (n, 4)
    xyz: FloatArray  # (n, 3) in the camera
    point: IntArray  # (n,) map point id or -1
    bow: NDArray[np.float32] = field(repr=False, default_factory=lambda: np.zeros(0, np.float32))


class _Points:
    """Map points in growable arrays; observations as {keyframe id: index in that keyframe}."""

    def __init__(self) -> None:
        self.pos = np.zeros((0, 3))
        self.words = np.zeros((0, 4), np.uint64)
        self.octave = np.zeros(0, np.int32)
        self.alive = np.zeros(0, bool)
        self.ref_kf = np.zeros(0, np.int64)
        self.first_kf = np.zeros(0, np.int64)
        self.visible = np.zeros(0, np.int64)
        self.found = np.zeros(0, np.int64)
        self.obs: list[dict[int, int]] = []

    def __len__(self) -> int:
        return len(self.alive)

    def add(self, pos: FloatArray, words: NDArray[np.uint64], octave: NDArray[np.int32], kf: int) -> IntArray:
        n = len(pos)
        start = len(self)
        self.pos = np.concatenate([self.pos, pos])
        self.words = np.concatenate([self.words, words])
        self.octave = np.concatenate([self.octave, octave])
        self.alive = np.concatenate([self.alive, np.ones(n, bool)])
        self.ref_kf = np.concatenate([self.ref_kf, np.full(n, kf, np.int64)])
        self.first_kf = np.concatenate([self.first_kf, np.full(n, kf, np.int64)])
        self.visible = np.concatenate([self.visible, np.ones(n, np.int64)])
        self.found = np.concatenate([self.found, np.ones(n, np.int64)])
        self.obs += [{} for _ in range(n)]
        return np.arange(start, start + n, dtype=np.int64)


@dataclass
class _BaProblem:
    """A local bundle adjustment as arrays (what :func:`solve_local_ba` takes), and how to map it back."""

    poses: FloatArray
    fixed: NDArray[np.bool_]
    points: FloatArray
    obs_kf: IntArray
    obs_pt: IntArray
    meas: FloatArray
    sigma: FloatArray
    octave: NDArray[np.int32]  # per observation (sigma = pixel_sigma * scale ** octave): what the mapper gets
    kf_list: list[int]
    pids: IntArray
    back: list[tuple[int, int, int]]  # per observation: keyframe id, index in it, point id


@dataclass
class _BaJob:
    """A local BA sent to the mapper process: what is needed to apply (or drop) its result."""

    id: int
    frame: int  # frame index at which it was sent
    map_id: int
    generation: int  # the map's generation then (a loop closure or merge moves the map: a new generation)
    problem: _BaProblem


@dataclass
class _Match:
    """A verified pose of a query against a map: T_map_cam, inlier pairs (query index, point id)."""

    pose: FloatArray
    query_idx: IntArray
    point_ids: IntArray
    kf_id: int


def _pose3(T: FloatArray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), np.asarray(T[:3, 3], np.float64))


def _rotation_angle(T: FloatArray) -> float:
    return float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def correction_gap(
    query_pose: FloatArray, query_verified: FloatArray, other_pose: FloatArray, other_verified: FloatArray
) -> tuple[float, float]:
    """How far a covisible keyframe's loop correction puts the query from the query's own (m, rad).

    ``*_pose``: the keyframe's pose in the map before the loop; ``*_verified``: its pose against the loop
    candidate. Moving the query with the covisible keyframe's correction (verified @ pose^-1) must land on
    the query's own verified pose: the two keyframes then agree about the loop (covisibility-window check).
    """
    moved = other_verified @ _inverse(other_pose) @ query_pose
    gap = _inverse(query_verified) @ moved
    return float(np.linalg.norm(gap[:3, 3])), _rotation_angle(gap)


def solve_local_ba(
    calib: StereoCalib,
    poses: FloatArray,
    fixed: NDArray[np.bool_],
    points: FloatArray,
    obs_kf: IntArray,
    obs_pt: IntArray,
    meas: FloatArray,
    sigma: FloatArray,
    iterations: int,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Stereo bundle adjustment with gtsam: poses (K, 4, 4) camera-to-map, points (P, 3), observations
    (obs_kf, obs_pt, (u_L, u_R, v), sigma px). Fixed poses get a tight prior (1e-6). Returns the optimised
    poses, points and each observation's chi-square (squared reprojection error over sigma^2; inf behind the
    camera). Pure arrays in and out, so it could run in another process."""
    K = gtsam.Cal3_S2Stereo(calib.fx, calib.fy, 0.0, calib.cx, calib.cy, calib.baseline_m)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    huber = gtsam.noiseModel.mEstimator.Huber.Create(float(np.sqrt(CHI2_STEREO)))
    noises: dict[float, Any] = {}
    X = gtsam.symbol_shorthand.X
    L = gtsam.symbol_shorthand.L
    for k in range(len(poses)):
        values.insert(X(k), _pose3(poses[k]))
        if fixed[k]:
            graph.add(
                gtsam.PriorFactorPose3(X(k), _pose3(poses[k]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
            )
    for j in range(len(points)):
        values.insert(L(j), np.asarray(points[j], np.float64))
    for i in range(len(obs_kf)):
        s = float(sigma[i])
        noise = noises.get(s)
        if noise is None:
            noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, s))
            noises[s] = noise
        m = gtsam.StereoPoint2(float(meas[i, 0]), float(meas[i, 1]), float(meas[i, 2]))
        graph.add(gtsam.GenericStereoFactor3D(m, noise, X(int(obs_kf[i])), L(int(obs_pt[i])), K))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    new_poses = np.array([result.atPose3(X(k)).matrix() for k in range(len(poses))])
    new_points = np.array([result.atPoint3(L(j)) for j in range(len(points))]).reshape(-1, 3)
    chi2 = stereo_chi2(calib, new_poses, new_points, obs_kf, obs_pt, meas, sigma)
    return new_poses, new_points, chi2


def stereo_chi2(
    calib: StereoCalib,
    poses: FloatArray,
    points: FloatArray,
    obs_kf: IntArray,
    obs_pt: IntArray,
    meas: FloatArray,
    sigma: FloatArray,
) -> FloatArray:
    """Squared stereo reprojection error over sigma^2 per observation (inf for a point behind the camera)."""
    T_cw = np.linalg.inv(poses)[obs_kf]
    pc = np.einsum("nij,nj->ni", T_cw[:, :3, :3], points[obs_pt]) + T_cw[:, :3, 3]
    z = pc[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    ul = calib.fx * pc[:, 0] / safe + calib.cx
    ur = calib.fx * (pc[:, 0] - calib.baseline_m) / safe + calib.cx
    v = calib.fy * pc[:, 1] / safe + calib.cy
    err = np.column_stack([ul, ur, v]) - meas
    chi2 = (err**2).sum(axis=1) / sigma**2
    return np.where(z > 1e-6, chi2, np.inf)


def solve_pose_graph(
    poses: FloatArray,
    fixed: NDArray[np.bool_],
    edges: list[tuple[int, int, FloatArray]],
    iterations: int = 20,
) -> FloatArray:
    """Pose graph with gtsam: ``BetweenFactorPose3`` per edge (i, j, T_i_j), equal weights (ORB-SLAM's
    essential graph uses identity information), fixed poses by a tight prior. Returns the optimised poses."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    X = gtsam.symbol_shorthand.X
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    for k in range(len(poses)):
        values.insert(X(k), _pose3(poses[k]))
        if fixed[k]:
            graph.add(
                gtsam.PriorFactorPose3(X(k), _pose3(poses[k]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
            )
    for i, j, T_ij in edges:
        graph.add(gtsam.BetweenFactorPose3(X(i), X(j), _pose3(T_ij), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return np.array([result.atPose3(X(k)).matrix() for k in range(len(poses))])


class StereoSLAM:
    """Stereo SLAM over rectified pairs; one :meth:`process` per pair (see the module docstring)."""

    def __init__(
        self,
        calib: StereoCalib,
        params: SlamParams | None = None,
        stereo: StereoParams = CAMERA_PARAMS,
        *,
        mapping: Mapping = "inline",
        threaded: bool = False,
        map_file: Path | None = None,
        timer: Callable[[], float] | None = None,
        vocabulary: Vocabulary | None = None,
    ) -> None:
        if mapping not in MAPPINGS:
            raise ValueError(f"mapping must be one of {', '.join(MAPPINGS)}, got {mapping!r}")
        self.mapping: Mapping = "thread" if threaded else mapping
        self.calib = calib
        self.params = params or SlamParams()
        self.stereo = stereo
        self.vo = StereoVO(calib, stereo)
        self.vocab = vocabulary or Vocabulary.load()
        self._scales = stereo.scale_factor ** np.arange(stereo.n_levels)
        self._timer = timer
        self.stage_ms: dict[str, float] = {}
        self.kfs: dict[int, _Keyframe] = {}
        self.pts = _Points()
        self.maps: dict[int, list[int]] = {}  # map id -> keyframe ids in order
        self._loop_edges: dict[int, list[tuple[int, int, FloatArray]]] = {}
        self._next_kf = 0
        self._next_map = 0
        self.map_id = -1
        self.frame_index = -1
        self.pose = np.eye(4)
        self._prev_pose = np.eye(4)
        self._velocity = np.eye(4)  # T_prev_cur
        self.tracking = TrackingState.NOT_INITIALIZED
        self.resets = 0
        self.loops = 0
        self.corrections = 0
        self.correction = np.eye(4)
        self._failures = 0
        self._lost = False  # relocalizing (the reported state may say LOST for other reasons too)
        self._lost_frames = 0
        self._last_kf = -1
        self._ref_tracked = 0
        self._last_pids = np.zeros(0, np.int64)
        self._recent_points: list[int] = []
        self.loop_log: list[tuple[int, int]] = []  # (frame of the query, frame of the loop keyframe)
        # The covisibility window's checks: (query frame, covisible frame, correction gap m, rad).
        self.loop_agreement: list[tuple[int, int, float, float]] = []
        self._loop_streak: tuple[int, int] = (-1, 0)  # (candidate kf, consecutive verifications)
        self._pending: FloatArray | None = None  # correction waiting to be applied to tracking
        self._pending_map: int | None = None
        self.counts: Counter[str] = Counter()
        self.ms: dict[str, list[float]] = {"track": [], "keyframe": [], "ba": [], "loop": []}
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._size = (2 * calib.cx + 1, 2 * calib.cy + 1)  # image width, height; set by the first frame
        self._lock = threading.RLock()
        self._queue: queue.Queue[int | None] | None = None
        self._worker: threading.Thread | None = None
        # mapping="process": the mapper, the BA in flight, the newest keyframe waiting for the mapper, each
        # map's generation (moved by a loop closure or merge), the mappers given up on (reaped in close()).
        self._mapper: ProcessMapper | None = None
        self._ba_job: _BaJob | None = None
        self._ba_waiting: int | None = None
        self._next_job = 0
        self._map_gen: Counter[int] = Counter()
        self._dead_mappers: list[ProcessMapper] = []
        self.mapper_failure: str | None = None  # why the mapper was given up on
        self.bytes: dict[str, list[int]] = {"job": [], "result": []}
        self.latency_frames: list[int] = []  # frames from sending a BA to applying it
        if map_file is not None:
            self._load(Path(map_file))
        if self.mapping == "thread":
            self._queue = queue.Queue()
            self._worker = threading.Thread(target=self._work, name="slam-mapping", daemon=True)
            self._worker.start()
        elif self.mapping == "process":
            self._mapper = ProcessMapper(
                calib,
                np.asarray(self.params.pixel_sigma * self._scales, np.float64),
                self.params.ba_iterations,
                self.params.mapper_nice,
            )

    # --- public ---------------------------------------------------------------------------------------------

    def process(self, left: np.ndarray, right: np.ndarray) -> SlamFrame:
        """Track one rectified stereo pair (8-bit grayscale) and return the pose in the current map."""
        t0 = self._now()
        cv2.setRNGSeed(self.params.seed)
        feats, pts = self.vo.observe(left, right)
        self._size = (float(left.shape[1]), float(left.shape[0]))
        self.frame_index += 1
        n_stereo = len(pts.xyz)
        n_inliers = 0
        is_kf = False
        new_kf: int | None = None
        with self._lock:
            if self._mapper is not None:
                self._poll_mapper()
            self._apply_pending()
            if self.map_id < 0 and not self.maps:
                if n_stereo >= self.params.min_stereo_points:
                    self._new_map(pts, np.eye(4))
                    self.tracking = TrackingState.OK
                    is_kf = True
                    new_kf = self._last_kf
            elif self.map_id < 0 or self._lost:
                n_inliers, is_kf, new_kf = self._recover(pts, n_stereo)
            else:
                n_inliers, is_kf, new_kf = self._track_frame(feats, pts)
        t1 = self._now()
        if new_kf is not None:
            if self._queue is not None:
                self._queue.put(new_kf)
            elif self.mapping == "process":
                with self._lock:
                    self._keyframe_work_async(new_kf)
                    self._apply_pending()
            else:
                self._keyframe_work(new_kf)
                with self._lock:
                    self._apply_pending()
        t2 = self._now()
        if self._timer is not None:
            self.ms["track"].append(1000.0 * (t1 - t0))
            if new_kf is not None:
                self.ms["keyframe"].append(1000.0 * (t2 - t0))
        return SlamFrame(
            self.pose.copy(),
            self.tracking,
            n_stereo,
            n_inliers,
            self.resets,
            self.map_id,
            self.corrections,
            self.correction.copy(),
            is_kf,
            self.loops,
        )

    def keyframes(self) -> list[tuple[int, np.ndarray]]:
        """(frame index, optimised 4x4 pose) of every keyframe of every map, in creation order."""
        with self._lock:
            return [(kf.frame, kf.pose.copy()) for kf in sorted(self.kfs.values(), key=lambda k: k.id)]

    def stats(self) -> dict[str, float | int]:
        with self._lock:
            out: dict[str, float | int] = {
                "keyframes": len(self.kfs),
                "map_points": int(self.pts.alive.sum()),
                "maps": len(self.maps),
                "resets": self.resets,
                "loops_accepted": self.loops,
                "corrections": self.corrections,
            }
            for key in (
                "loop_candidates",
                "loops_detected",
                "loops_rejected",
                "loops_covisible",
                "loops_disagreeing",
                "relocalizations",
                "merges",
                "ba_runs",
                "culled_points",
                "ba_outliers",
            ):
                out[key] = int(self.counts[key])
            for key, values in self.ms.items():
                if values:
                    out[f"{key}_ms_median"] = float(np.median(values))
                    out[f"{key}_ms_p95"] = float(np.percentile(values, 95))
                    out[f"{key}_ms_max"] = float(np.max(values))
            if self.mapping == "process":
                # sent = applied + stale + failed + dropped (+ 1 in flight); waiting keyframes superseded by
                # a newer one while the mapper was busy are not sent.
                for key in ("ba_sent", "ba_stale", "ba_failed", "ba_dropped", "ba_superseded", "ba_unmapped"):
                    out[key] = int(self.counts[key])
                out["mapper_failures"] = int(self.counts["mapper_failures"])
                for key, sizes in self.bytes.items():
                    if sizes:
                        out[f"{key}_bytes_median"] = float(np.median(sizes))
                        out[f"{key}_bytes_max"] = int(np.max(sizes))
                if self.latency_frames:
                    out["ba_latency_frames_median"] = float(np.median(self.latency_frames))
                    out["ba_latency_frames_max"] = int(np.max(self.latency_frames))
            return out

    def close(self) -> None:
        """Stop the mapping thread (after the keyframes already queued), or stop and reap the mapper
        process (a BA still in flight is dropped)."""
        if self._queue is not None and self._worker is not None:
            self._queue.put(None)
            self._worker.join()
            self._queue = None
            self._worker = None
        with self._lock:
            mappers = self._dead_mappers + ([self._mapper] if self._mapper is not None else [])
            self._mapper = None
            self._dead_mappers = []
            if self._ba_job is not None:
                self.counts["ba_dropped"] += 1
            self._ba_job = None
        for mapper in mappers:
            mapper.close()

    def flush(self, timeout_s: float = 60.0) -> bool:
        """Wait until the mapping thread has worked through its queue, or until the mapper process has
        answered the BA in flight and the one waiting (benches and tests: the real-time path never waits).
        False when the mapper did not finish within ``timeout_s`` (it is then still running)."""
        if self._queue is not None:
            self._queue.join()
        deadline = time.monotonic() + timeout_s
        while self._mapper is not None and (self._ba_job is not None or self._ba_waiting is not None):
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            with self._lock:
                self._poll_mapper(min(remaining, 0.5))
        return True

    def wait_mapper(self, timeout_s: float = 30.0) -> bool:
        """Wait for the mapper process's hello (benches and tests); True at once for the other mappings."""
        deadline = time.monotonic() + timeout_s
        while self._mapper is not None and not self._mapper.ready:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            with self._lock:
                self._poll_mapper(min(remaining, 0.5))
        return self.mapping != "process" or self._mapper is not None

    @property
    def mapper_pid(self) -> int | None:
        """The mapper process's id (None without one, or after it was given up on)."""
        return self._mapper.pid if self._mapper is not None else None

    # --- tracking -------------------------------------------------------------------------------------------

    def _now(self) -> float:
        return self._timer() if self._timer is not None else 0.0

    def _track_frame(self, feats: _Features, pts: _StereoPoints) -> tuple[int, bool, int | None]:
        """Track the left image's features (all of them: a map point needs no stereo match in the current
        frame to constrain its pose) against the local map; RECENTLY_LOST / LOST on failure."""
        p = self.params
        pred = self.pose @ self._velocity
        result = None
        if len(feats.uv) >= 4:
            result = self._track_local(feats, pred, p.motion_radius_px)
            if result is None:
                result = self._track_ratio(feats)
        if result is None:
            self._failures += 1
            if self._failures < p.lost_after:
                self.tracking = TrackingState.RECENTLY_LOST
                self._prev_pose, self.pose = self.pose, pred
            else:
                self.tracking = TrackingState.LOST
                self._lost = True
                self._lost_frames = 0
                log.info("tracking lost after %d failed frames (frame %d)", self._failures, self.frame_index)
            return 0, False, None
        T, q_idx, pids = result
        self._failures = 0
        self._prev_pose, self.pose = self.pose, T
        self._velocity = _inverse(self._prev_pose) @ self.pose
        self.tracking = TrackingState.OK
        self.pts.found[pids] += 1
        self._last_pids = pids
        n_inliers = len(pids)
        # The matched features that have a stereo point: what a keyframe keeps as stereo observations.
        stereo_of = np.full(len(feats.uv), -1, np.int64)
        if pts.index is not None:
            stereo_of[pts.index] = np.arange(len(pts.index))
        s_idx = stereo_of[q_idx]
        has = s_idx >= 0
        if self._needs_keyframe(pts, n_inliers, int(has.sum())):
            kf = self._insert_keyframe(pts, T, s_idx[has], pids[has])
            return n_inliers, True, kf
        return n_inliers, False, None

    def _local_point_ids(self) -> IntArray:
        p = self.params
        counter: Counter[int] = Counter()
        for pid in self._last_pids.tolist():
            if self.pts.alive[pid]:
                for kf in self.pts.obs[pid]:
                    counter[kf] += 1
        local = [kf for kf, _ in sorted(counter.items(), key=lambda kv: (-kv[1], kv[0]))[: p.local_keyframes]]
        if self._last_kf >= 0 and self._last_kf not in local:
            local.append(self._last_kf)
            local += [k for k in self._covisible(self._last_kf)[: p.local_keyframes // 2] if k not in local]
        ids = np.concatenate([self.kfs[k].point for k in local if k in self.kfs] or [np.zeros(0, np.int64)])
        ids = np.unique(ids[ids >= 0])
        return ids[self.pts.alive[ids]]

    def _track_local(
        self, pts: _Features | _StereoPoints, pred: FloatArray, radius_px: float
    ) -> tuple[FloatArray, IntArray, IntArray] | None:
        ids = self._local_point_ids()
        if len(ids) < self.params.min_inliers:
            return None
        q, pid = self._project_match(pts, pred, ids, radius_px, count_visible=True)
        return self._solve(pts, q, pid, ids)

    def _track_ratio(self, pts: _Features | _StereoPoints) -> tuple[FloatArray, IntArray, IntArray] | None:
        """Fallback after a failed motion-model track: descriptor matches against the last keyframe."""
        if self._last_kf < 0:
            return None
        kf = self.kfs[self._last_kf]
        has = kf.point >= 0
        pids = kf.point[has]
        pids = pids[self.pts.alive[pids]]
        if len(pids) < self.params.min_inliers:
            return None
        q, pid = self._ratio_match(
            pts.words, self.pts.words[pids], pids, self.params.ratio, self.params.max_track_hamming
        )
        ids = self._local_point_ids()
        return self._solve(pts, q, pid, ids)

    def _ratio_match(
        self,
        words: NDArray[np.uint64],
        map_words: NDArray[np.uint64],
        pids: IntArray,
        ratio: float,
        max_ham: int,
    ) -> tuple[IntArray, IntArray]:
        """Query-to-map matches by Lowe's ratio test and an absolute bound, one-to-one."""
        if len(words) < 2 or len(map_words) < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        pairs = self._matcher.knnMatch(
            words.view(np.uint8), np.ascontiguousarray(map_words).view(np.uint8), k=2
        )
        qi, ti, dist = [], [], []
        for m in pairs:
            if len(m) == 2 and m[0].distance < max_ham and m[0].distance < ratio * m[1].distance:
                qi.append(m[0].queryIdx)
                ti.append(m[0].trainIdx)
                dist.append(m[0].distance)
        q, t = _one_to_one(np.array(qi, np.int64), np.array(ti, np.int64), np.array(dist))
        return q, pids[t]

    def _project_match(
        self,
        pts: _Features | _StereoPoints,
        T_wc: FloatArray,
        ids: IntArray,
        radius_px: float,
        count_visible: bool = False,
    ) -> tuple[IntArray, IntArray]:
        """Map points ``ids`` projected with T_wc, matched to the frame's stereo points in a window (scaled
        with the point's octave), one octave apart at most, best Hamming below the bound, one-to-one."""
        T_cw = _inverse(T_wc)
        pc = self.pts.pos[ids] @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = pc[:, 2]
        front = z > 0.1
        safe = np.where(front, z, 1.0)
        uv = np.column_stack(
            [self.calib.fx * pc[:, 0] / safe + self.calib.cx, self.calib.fy * pc[:, 1] / safe + self.calib.cy]
        )
        w, h = self._size
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        ids, uv = ids[inside], uv[inside]
        if count_visible:
            self.pts.visible[ids] += 1
        if len(ids) == 0 or len(pts.uv) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        radius = np.asarray(radius_px * self._scales[self.pts.octave[ids]], np.float64)
        iq, it = _window_pairs(uv, radius, pts.uv.astype(np.float64))
        ok = np.abs(self.pts.octave[ids[iq]] - pts.octave[it]) <= 1
        iq, it = iq[ok], it[ok]
        dist = _hamming(self.pts.words[ids[iq]], pts.words[it])
        qm, tm, dm = _best_pairs(iq, it, dist)
        ok = dm < self.params.max_track_hamming
        qm, tm = _one_to_one(qm[ok], tm[ok], dm[ok])
        return tm, ids[qm]

    def _solve(
        self,
        pts: _Features | _StereoPoints,
        q: IntArray,
        pid: IntArray,
        guide_ids: IntArray,
        ransac_min: int = 0,
        final_min: int = 0,
        radii: tuple[float, ...] | None = None,
    ) -> tuple[FloatArray, IntArray, IntArray] | None:
        """EPnP RANSAC at 2 px (at least ``ransac_min`` inliers), LM, guided passes over ``guide_ids`` at
        each of ``radii`` (default: the tracking's one), inliers re-selected at 2 px and refined, at least
        ``final_min`` at the end. Defaults: the tracking's ``min_inliers`` throughout. Returns T_map_cam and
        the inlier pairs (frame stereo index, point id), or None."""
        p = self.params
        ransac_min = ransac_min or p.min_inliers
        final_min = final_min or p.min_inliers
        radii = (p.guided_radius_px,) if radii is None else radii
        if len(q) < max(ransac_min, 4):
            return None
        k_mat = self.calib.camera_matrix
        obj = self.pts.pos[pid].astype(np.float64)
        img = pts.uv[q].astype(np.float64)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj,
            img,
            k_mat,
            None,
            iterationsCount=p.ransac_iterations,
            reprojectionError=p.ransac_px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < ransac_min:
            return None
        idx = inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], k_mat, None, rvec, tvec)
        for radius in radii:
            if radius <= 0 or len(guide_ids) == 0:
                continue
            # The first matching throws away ambiguous but correct matches; with the pose known, search
            # again near each map point's projection (ORB-SLAM's search by projection).
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.ravel()
            q2, pid2 = self._project_match(pts, _inverse(T), guide_ids, radius)
            if len(q2) >= len(idx):
                q, pid = q2, pid2
                obj = self.pts.pos[pid].astype(np.float64)
                img = pts.uv[q].astype(np.float64)
            projected, _ = cv2.projectPoints(obj, rvec, tvec, k_mat, None)
            idx = np.flatnonzero(np.linalg.norm(projected.reshape(-1, 2) - img, axis=1) < p.ransac_px)
            if len(idx) < 4:
                return None
            rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], k_mat, None, rvec, tvec)
        # Re-select inliers at the same 2 px and refine, twice: EPnP on a minimal sample is noisier than the
        # gate, so the first inlier set is both incomplete and slightly contaminated.
        for _ in range(2):
            projected, _ = cv2.projectPoints(obj, rvec, tvec, k_mat, None)
            idx = np.flatnonzero(np.linalg.norm(projected.reshape(-1, 2) - img, axis=1) < p.ransac_px)
            if len(idx) < final_min:
                return None
            rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], k_mat, None, rvec, tvec)
        projected, _ = cv2.projectPoints(obj, rvec, tvec, k_mat, None)
        idx = np.flatnonzero(np.linalg.norm(projected.reshape(-1, 2) - img, axis=1) < p.ransac_px)
        if len(idx) < final_min:
            return None
        T_cw = np.eye(4)
        T_cw[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cw[:3, 3] = tvec.ravel()
        return _inverse(T_cw), q[idx], pid[idx]

    # --- keyframes ------------------------------------------------------------------------------------------

    def _needs_keyframe(self, pts: _StereoPoints, n_inliers: int, n_stereo_tracked: int) -> bool:
        p = self.params
        kf = self.kfs[self._last_kf]
        n_kfs = len(self.maps[self.map_id])
        ref_ratio = p.kf_ref_ratio if n_kfs >= 2 else 0.4
        # ORB-SLAM3 counts a stereo observation twice and asks for 3 observations once the map has more
        # than two keyframes (seen by two keyframes), 2 before (seen by one).
        min_kfs = 2 if n_kfs > 2 else 1
        pids = kf.point[kf.point >= 0]
        pids = pids[self.pts.alive[pids]]
        n_ref = sum(1 for pid in pids.tolist() if len(self.pts.obs[pid]) >= min_kfs)
        # Every stereo point is "close" here (depth capped at the front end's max_depth_baselines).
        untracked = len(pts.xyz) - n_stereo_tracked
        close = n_stereo_tracked < p.kf_close_tracked and untracked > p.kf_close_untracked
        motion = _inverse(kf.pose) @ self.pose
        return bool(
            n_inliers < ref_ratio * n_ref
            or close
            or float(np.linalg.norm(motion[:3, 3])) > p.kf_max_translation_m
            or _rotation_angle(motion) > p.kf_max_rotation_rad
        )

    def _make_keyframe(self, pts: _StereoPoints, T: FloatArray, map_id: int) -> _Keyframe:
        uv = pts.uv.astype(np.float64)
        ur = uv[:, 0] - self.calib.bf / pts.xyz[:, 2]
        kf = _Keyframe(
            self._next_kf,
            self.frame_index,
            map_id,
            T.copy(),
            uv,
            ur,
            pts.octave.copy(),
            pts.words.copy(),
            pts.xyz.copy(),
            np.full(len(uv), -1, np.int64),
            self.vocab.bow(pts.words),
        )
        self._next_kf += 1
        self.kfs[kf.id] = kf
        self.maps[map_id].append(kf.id)
        return kf

    def _add_new_points(self, kf: _Keyframe) -> None:
        free = np.flatnonzero(kf.point < 0)
        pos = kf.xyz[free] @ kf.pose[:3, :3].T + kf.pose[:3, 3]
        ids = self.pts.add(pos, kf.words[free], kf.octave[free], kf.id)
        kf.point[free] = ids
        for i, pid in zip(free.tolist(), ids.tolist(), strict=True):
            self.pts.obs[pid][kf.id] = i
        self._recent_points += ids.tolist()

    def _insert_keyframe(self, pts: _StereoPoints, T: FloatArray, q_idx: IntArray, pids: IntArray) -> int:
        kf = self._make_keyframe(pts, T, self.map_id)
        for i, pid in zip(q_idx.tolist(), pids.tolist(), strict=True):
            kf.point[i] = pid
            self.pts.obs[pid][kf.id] = i
            # The newest view's descriptor and octave: the map keeps matching as the viewpoint changes.
            self.pts.words[pid] = kf.words[i]
            self.pts.octave[pid] = kf.octave[i]
        self._add_new_points(kf)
        self._last_kf = kf.id
        return kf.id

    def _new_map(self, pts: _StereoPoints, T: FloatArray) -> int:
        map_id = self._next_map
        self._next_map += 1
        self.maps[map_id] = []
        self._loop_edges[map_id] = []
        self.map_id = map_id
        kf = self._make_keyframe(pts, T, map_id)
        self._add_new_points(kf)
        self._last_kf = kf.id
        self.pose = T.copy()
        self._prev_pose = T.copy()
        self._velocity = np.eye(4)
        self._last_pids = kf.point.copy()
        self._failures = 0
        log.info("map %d started at keyframe %d (frame %d)", map_id, kf.id, self.frame_index)
        return kf.id

    def _covisible(self, kf_id: int, min_shared: int | None = None) -> list[int]:
        """Keyframes sharing at least ``min_shared`` points with ``kf_id``, most shared first."""
        threshold = self.params.min_covisible if min_shared is None else min_shared
        counter: Counter[int] = Counter()
        kf = self.kfs[kf_id]
        for pid in kf.point[kf.point >= 0].tolist():
            if self.pts.alive[pid]:
                counter.update(self.pts.obs[pid].keys())
        counter.pop(kf_id, None)
        return [k for k, c in sorted(counter.items(), key=lambda kv: (-kv[1], kv[0])) if c >= threshold]

    # --- local mapping --------------------------------------------------------------------------------------

    def _work(self) -> None:
        assert self._queue is not None
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                self._keyframe_work(item)
            finally:
                self._queue.task_done()

    def _keyframe_work(self, kf_id: int) -> None:
        """Local mapping and loop closing for a new keyframe."""
        with self._lock:
            if kf_id not in self.kfs:
                return
            self._cull_points(kf_id)
            problem = self._ba_problem(kf_id)
        if problem is not None:
            t0 = self._now()
            pr = problem
            result = solve_local_ba(
                self.calib,
                pr.poses,
                pr.fixed,
                pr.points,
                pr.obs_kf,
                pr.obs_pt,
                pr.meas,
                pr.sigma,
                self.params.ba_iterations,
            )
            if self._timer is not None:
                self.ms["ba"].append(1000.0 * (self._now() - t0))
            new_poses, new_points, chi2 = result
            with self._lock:
                self._apply_ba(problem, new_poses, new_points, chi2 > CHI2_STEREO)
        t0 = self._now()
        with self._lock:
            self._detect_loop_or_merge(kf_id)
        if self._timer is not None:
            self.ms["loop"].append(1000.0 * (self._now() - t0))

    # --- local mapping in the mapper process (mapping="process") --------------------------------------------

    def _keyframe_work_async(self, kf_id: int) -> None:
        """Local mapping for a new keyframe with the BA in the mapper: cull here, send the BA (or let the
        keyframe wait while one is in flight), detect loops and merges here."""
        if kf_id not in self.kfs:
            return
        self._cull_points(kf_id)
        if self._mapper is None:
            self.counts["ba_unmapped"] += 1  # the mapper was given up on: no local BA
        elif self._mapper.ready and self._ba_job is None:
            self._submit_ba(kf_id)
        else:
            if self._ba_waiting is not None:
                self.counts["ba_superseded"] += 1
            self._ba_waiting = kf_id
        t0 = self._now()
        self._detect_loop_or_merge(kf_id)
        if self._timer is not None:
            self.ms["loop"].append(1000.0 * (self._now() - t0))

    def _submit_ba(self, kf_id: int) -> None:
        assert self._mapper is not None
        self._ba_waiting = None
        if kf_id not in self.kfs:
            return
        problem = self._ba_problem(kf_id)
        if problem is None:
            return
        pr = problem
        data = encode_job(
            self._next_job, pr.poses, pr.fixed, pr.points, pr.obs_kf, pr.obs_pt, pr.meas, pr.octave
        )
        map_id = self.kfs[kf_id].map_id
        self._ba_job = _BaJob(self._next_job, self.frame_index, map_id, self._map_gen[map_id], problem)
        self._next_job += 1
        self._mapper.submit(data)
        self.counts["ba_sent"] += 1
        self.bytes["job"].append(len(data))

    def _poll_mapper(self, timeout_s: float = 0.0) -> None:
        """Apply what the mapper has sent back; give it up when it exited, never started or hangs; send the
        waiting keyframe's BA when it is free. Never waits unless ``timeout_s`` (benches and tests)."""
        mapper = self._mapper
        if mapper is None:
            return
        for msg in mapper.poll(timeout_s):
            self._ba_result(msg)
        p = self.params
        job = self._ba_job
        if mapper.failed is not None:
            self._mapper_down(mapper.failed)
        elif not mapper.ready and self.frame_index >= p.mapper_start_frames:
            self._mapper_down(f"no hello from the mapper process after {self.frame_index} frames")
        elif job is not None and self.frame_index - job.frame > p.mapper_timeout_frames:
            self._mapper_down(f"no answer to a local BA in {self.frame_index - job.frame} frames")
        elif mapper.ready and self._ba_job is None and self._ba_waiting is not None:
            self._submit_ba(self._ba_waiting)

    def _ba_result(self, msg: dict[str, Any]) -> None:
        job = self._ba_job
        if job is None or msg.get("id") != job.id:
            log.warning("mapper sent a result for job %s, none of that id in flight: dropped", msg.get("id"))
            return
        self._ba_job = None
        self.latency_frames.append(self.frame_index - job.frame)
        if "error" in msg:
            self.counts["ba_failed"] += 1
            log.warning("local BA failed in the mapper: %s", msg["error"])
            return
        if job.map_id not in self.maps or self._map_gen[job.map_id] != job.generation:
            # A loop closure or merge moved the map since it was sent: the result is in the old frame.
            self.counts["ba_stale"] += 1
            return
        pr = job.problem
        try:
            result = decode_result(msg, pr.poses, pr.fixed)
        except (KeyError, ValueError, TypeError) as exc:
            self.counts["ba_failed"] += 1
            log.warning("malformed result from the mapper (%s): dropped", exc)
            return
        if result.points.shape != pr.points.shape or len(result.outlier) != len(pr.obs_kf):
            self.counts["ba_failed"] += 1
            log.warning("mapper result of the wrong shape: dropped")
            return
        self.bytes["result"].append(sum(a.nbytes for a in (msg["poses"], msg["points"], msg["outlier"])))
        self.ms["ba"].append(result.solve_ms)
        self._apply_ba(pr, result.poses, result.points, result.outlier)

    def _mapper_down(self, reason: str) -> None:
        """Fail closed: kill the mapper and track on without local BA (counted, logged once)."""
        mapper = self._mapper
        if mapper is None:
            return
        mapper.kill(reason)
        self._dead_mappers.append(mapper)
        self._mapper = None
        if self._ba_job is not None:
            self.counts["ba_dropped"] += 1
        self._ba_job = None
        self._ba_waiting = None
        self.counts["mapper_failures"] += 1
        self.mapper_failure = reason
        log.warning("SLAM mapper process given up (%s): tracking goes on without local BA", reason)

    def _cull_points(self, kf_id: int) -> None:
        """ORB-SLAM's MapPointCulling over the recently created points."""
        p = self.params
        keep = []
        for pid in self._recent_points:
            if not self.pts.alive[pid]:
                continue
            age = kf_id - int(self.pts.first_kf[pid])
            if self.pts.found[pid] < p.cull_found_ratio * self.pts.visible[pid]:
                self._kill_point(pid)
            elif age >= 2 and len(self.pts.obs[pid]) < p.cull_min_keyframes:
                self._kill_point(pid)
            elif age < 3:
                keep.append(pid)
        self._recent_points = keep

    def _kill_point(self, pid: int) -> None:
        for kf_id, idx in self.pts.obs[pid].items():
            kf = self.kfs.get(kf_id)
            if kf is not None and kf.point[idx] == pid:
                kf.point[idx] = -1
        self.pts.obs[pid] = {}
        self.pts.alive[pid] = False
        self.counts["culled_points"] += 1

    def _ba_problem(self, kf_id: int) -> _BaProblem | None:
        p = self.params
        kf = self.kfs[kf_id]
        window = [kf_id] + self._covisible(kf_id)[: p.ba_window - 1]
        pids = np.unique(np.concatenate([self.kfs[k].point for k in window]))
        pids = pids[pids >= 0]
        pids = pids[self.pts.alive[pids]]
        if len(pids) == 0:
            return None
        first = self.maps[kf.map_id][0]
        observers = sorted({k for pid in pids.tolist() for k in self.pts.obs[pid]})
        kf_list = sorted(set(window) | set(observers))
        fixed = np.array([(k not in window) or k == first for k in kf_list])
        if fixed.all():
            return None
        if not fixed.any():
            fixed[0] = True  # gauge: the oldest keyframe of the window
        kf_index = {k: i for i, k in enumerate(kf_list)}
        pt_index = {pid: j for j, pid in enumerate(pids.tolist())}
        obs_kf, obs_pt, meas, sig, octave, back = [], [], [], [], [], []
        for pid in pids.tolist():
            for k, idx in self.pts.obs[pid].items():
                if k not in kf_index:
                    continue
                o = self.kfs[k]
                obs_kf.append(kf_index[k])
                obs_pt.append(pt_index[pid])
                meas.append((o.uv[idx, 0], o.ur[idx], o.uv[idx, 1]))
                sig.append(p.pixel_sigma * self._scales[o.octave[idx]])
                octave.append(o.octave[idx])
                back.append((k, idx, pid))
        if len(obs_kf) < 10:
            return None
        return _BaProblem(
            np.array([self.kfs[k].pose for k in kf_list]),
            fixed,
            self.pts.pos[pids].copy(),
            np.array(obs_kf, np.int64),
            np.array(obs_pt, np.int64),
            np.array(meas, np.float64),
            np.array(sig, np.float64),
            np.array(octave, np.int32),
            kf_list,
            pids,
            back,
        )

    def _apply_ba(
        self, problem: _BaProblem, new_poses: FloatArray, new_points: FloatArray, outlier: NDArray[np.bool_]
    ) -> None:
        """Write a solved BA back: free keyframes' poses, the points still alive, and drop the observations
        beyond the chi-square gate (``outlier``). The map may have changed since the problem was built
        (thread, process): keyframes, points and observations that are gone are skipped."""
        fixed, kf_list, pids, back = problem.fixed, problem.kf_list, problem.pids, problem.back
        self.counts["ba_runs"] += 1
        if not (np.all(np.isfinite(new_poses)) and np.all(np.isfinite(new_points))):
            log.warning("local BA diverged; result dropped")
            return
        for i, k in enumerate(kf_list):
            if not fixed[i] and k in self.kfs:
                self.kfs[k].pose = new_poses[i]
        alive = self.pts.alive[pids]
        self.pts.pos[pids[alive]] = new_points[alive]
        bad = np.flatnonzero(outlier)
        for i in bad.tolist():
            k, idx, pid = back[i]
            kf = self.kfs.get(k)
            if kf is not None and kf.point[idx] == pid:
                kf.point[idx] = -1
            self.pts.obs[pid].pop(k, None)
            if not self.pts.obs[pid] and self.pts.alive[pid]:
                self.pts.alive[pid] = False
        self.counts["ba_outliers"] += len(bad)

    # --- place recognition, loops, merges -------------------------------------------------------------------

    def _verify(self, query: _StereoPoints, cand: int) -> _Match | None:
        """Geometric verification of a query (stereo points) against a candidate keyframe's local map:
        descriptor matches with the ratio test, EPnP RANSAC, a guided pass, at least loop_min_inliers."""
        p = self.params
        local = [cand] + self._covisible(cand)[:5]
        pids = np.unique(np.concatenate([self.kfs[k].point for k in local]))
        pids = pids[pids >= 0]
        pids = pids[self.pts.alive[pids]]
        if len(pids) < p.loop_min_inliers:
            return None
        q, pid = self._ratio_match(query.words, self.pts.words[pids], pids, p.loop_ratio, p.loop_max_hamming)
        if len(q) < p.verify_min_matches:
            return None
        # ORB-SLAM's relocalization: a few unambiguous matches give a first pose (15 matches, 10 RANSAC
        # inliers), searches by projection in the candidate's local map at 10 then 4 px find the rest.
        solved = self._solve(
            query,
            q,
            pid,
            pids,
            ransac_min=p.verify_ransac_inliers,
            final_min=p.loop_min_inliers,
            radii=(p.verify_radius_px, p.guided_radius_px),
        )
        if solved is None:
            return None
        T, qi, pi = solved
        if len(qi) < p.loop_min_inliers:
            return None
        # Stereo check: the query's own depths must agree with the map points' depths in the solved pose
        # (PnP alone constrains bearings only).
        pc = (self.pts.pos[pi] - T[:3, 3]) @ T[:3, :3]
        dz = np.abs(pc[:, 2] - query.xyz[qi, 2]) / query.xyz[qi, 2]
        qi, pi = qi[dz < 0.1], pi[dz < 0.1]
        if len(qi) < p.loop_min_inliers:
            return None
        return _Match(T, qi, pi, cand)

    def _candidates(self, bow: NDArray[np.float32], kf_ids: list[int], n: int, floor: float) -> list[int]:
        if not kf_ids:
            return []
        mat = np.array([self.kfs[k].bow for k in kf_ids])
        s = score(bow, mat)
        order = np.lexsort((np.array(kf_ids), -s))
        return [kf_ids[i] for i in order[:n] if s[i] >= floor]

    def _detect_loop_or_merge(self, kf_id: int) -> None:
        p = self.params
        kf = self.kfs.get(kf_id)
        if kf is None:
            return
        own = self.maps[kf.map_id]
        query = _StereoPoints(kf.uv.astype(np.float32), kf.octave, kf.words, kf.xyz)
        covis = set(self._covisible(kf_id, 1))
        # ORB-SLAM's floor: the lowest score of the keyframe's covisible neighbours.
        covis_scores = [float(score(kf.bow, self.kfs[k].bow)) for k in self._covisible(kf_id)]
        floor = max(p.loop_min_score, min(covis_scores) if covis_scores else 0.0)
        # Map merge first: another map that this keyframe sees.
        others = [k for m, ks in self.maps.items() if m != kf.map_id for k in ks]
        for cand in self._candidates(kf.bow, others, p.loop_candidates, floor):
            match = self._verify(query, cand)
            if match is not None:
                self._merge(kf, match)
                return
        old = [k for k in own if k < kf_id - p.loop_min_kf_gap and k not in covis]
        best: _Match | None = None
        for cand in self._candidates(kf.bow, old, p.loop_candidates, floor):
            self.counts["loop_candidates"] += 1
            match = self._verify(query, cand)
            if match is None:
                self.counts["loops_rejected"] += 1
                continue
            self.counts["loops_detected"] += 1
            best = match
            break
        if best is None:
            self._loop_streak = (-1, 0)
            return
        prev, streak = self._loop_streak
        near = prev >= 0 and (best.kf_id == prev or best.kf_id in self._covisible(prev, 1) or prev in covis)
        streak = streak + 1 if (near or prev < 0) else 1
        if streak < p.loop_consistency:
            streak += self._covisible_agreement(kf, best, p.loop_consistency - streak)
        self._loop_streak = (best.kf_id, streak)
        if streak >= p.loop_consistency:
            self._close_loop(kf, best)
            self._loop_streak = (-1, 0)

    def _covisible_agreement(self, kf: _Keyframe, match: _Match, needed: int) -> int:
        """How many (at most ``needed``) of the query's covisible keyframes verify against the same candidate
        with the same correction (``SlamParams.loop_covisible_checks``)."""
        p = self.params
        if needed <= 0 or p.loop_covisible_checks <= 0:
            return 0
        agree = 0
        window = [
            c
            for c in self._covisible(kf.id)
            if c in self.kfs and self.kfs[c].map_id == kf.map_id and c > match.kf_id + p.loop_min_kf_gap
        ]
        for c in window[: p.loop_covisible_checks]:
            other = self.kfs[c]
            query = _StereoPoints(other.uv.astype(np.float32), other.octave, other.words, other.xyz)
            found = self._verify(query, match.kf_id)
            if found is None:
                continue
            gap_m, gap_rad = correction_gap(kf.pose, match.pose, other.pose, found.pose)
            self.loop_agreement.append((kf.frame, other.frame, gap_m, gap_rad))
            if gap_m > p.loop_agree_m or gap_rad > p.loop_agree_rad:
                self.counts["loops_disagreeing"] += 1
                continue
            self.counts["loops_covisible"] += 1
            agree += 1
            if agree >= needed:
                break
        return agree

    def _close_loop(self, kf: _Keyframe, match: _Match) -> None:
        map_kfs = self.maps[kf.map_id]
        index = {k: i for i, k in enumerate(map_kfs)}
        old = np.array([self.kfs[k].pose for k in map_kfs])
        C = match.pose @ _inverse(kf.pose)
        init = old.copy()
        corrected = {kf.id} | set(self._covisible(kf.id)[: self.params.ba_window])
        for k in corrected:
            if k in index and k != match.kf_id:
                init[index[k]] = C @ old[index[k]]
        edges: list[tuple[int, int, FloatArray]] = []
        for a, b in zip(map_kfs[:-1], map_kfs[1:], strict=True):
            edges.append((index[a], index[b], _inverse(old[index[a]]) @ old[index[b]]))
        for k in map_kfs:
            for c in self._covisible(k, self.params.essential_min_shared):
                if c in index and c > k and c != k + 1:
                    edges.append((index[k], index[c], _inverse(old[index[k]]) @ old[index[c]]))
        self._loop_edges[kf.map_id].append(
            (match.kf_id, kf.id, _inverse(self.kfs[match.kf_id].pose) @ match.pose)
        )
        for a, b, T_ab in self._loop_edges[kf.map_id]:
            if a in index and b in index:
                edges.append((index[a], index[b], T_ab))
        fixed = np.zeros(len(map_kfs), bool)
        fixed[0] = True
        fixed[index[match.kf_id]] = True
        t0 = self._now()
        new = solve_pose_graph(init, fixed, edges)
        log.info(
            "loop closed: keyframe %d (frame %d) with %d (frame %d), %d inliers, correction %.3f m; "
            "pose graph of %d keyframes, %d edges",
            kf.id,
            kf.frame,
            match.kf_id,
            self.kfs[match.kf_id].frame,
            len(match.point_ids),
            float(np.linalg.norm(C[:3, 3])),
            len(map_kfs),
            len(edges),
        )
        self._move_map(kf.map_id, map_kfs, old, new)
        self._fuse(kf, match)
        self.loops += 1
        self.loop_log.append((kf.frame, self.kfs[match.kf_id].frame))
        self._announce(new[index[kf.id]] @ _inverse(old[index[kf.id]]), kf.map_id)
        if self._timer is not None:
            self.ms.setdefault("pose_graph", []).append(1000.0 * (self._now() - t0))

    def _move_map(self, map_id: int, kf_ids: list[int], old: FloatArray, new: FloatArray) -> None:
        """Keyframes to their new poses, and every point of the map with its reference keyframe."""
        self._map_gen[map_id] += 1  # a BA of this map in flight is now in the old frame
        delta = {k: new[i] @ _inverse(old[i]) for i, k in enumerate(kf_ids)}
        for i, k in enumerate(kf_ids):
            self.kfs[k].pose = new[i]
        pids = np.flatnonzero(self.pts.alive & np.isin(self.pts.ref_kf, np.array(kf_ids)))
        if len(pids) == 0:
            return
        D = np.array([delta[int(r)] for r in self.pts.ref_kf[pids]])
        self.pts.pos[pids] = np.einsum("nij,nj->ni", D[:, :3, :3], self.pts.pos[pids]) + D[:, :3, 3]

    def _fuse(self, kf: _Keyframe, match: _Match) -> None:
        """The query keyframe's matched features take the old map's points; duplicates are replaced."""
        for i, old_pid in zip(match.query_idx.tolist(), match.point_ids.tolist(), strict=True):
            if not self.pts.alive[old_pid]:
                continue
            cur = int(kf.point[i])
            if cur == old_pid:
                continue
            if cur >= 0 and self.pts.alive[cur]:
                for k, idx in self.pts.obs[cur].items():
                    if k in self.pts.obs[old_pid]:
                        self.kfs[k].point[idx] = -1
                        continue
                    self.kfs[k].point[idx] = old_pid
                    self.pts.obs[old_pid][k] = idx
                self.pts.obs[cur] = {}
                self.pts.alive[cur] = False
            elif kf.id not in self.pts.obs[old_pid]:
                kf.point[i] = old_pid
                self.pts.obs[old_pid][kf.id] = i

    def _merge(self, kf: _Keyframe, match: _Match) -> None:
        """Join the keyframe's map and the matched one: the older map's id and frame survive, the newer
        map's keyframes and points move into it. The pose is announced as corrected when its map moved."""
        src = kf.map_id
        dst = self.kfs[match.kf_id].map_id
        T = match.pose @ _inverse(kf.pose)  # T_dst_src
        keep, gone = min(src, dst), max(src, dst)
        T_keep_gone = T if gone == src else _inverse(T)
        gone_kfs = self.maps.pop(gone)
        self._map_gen[keep] += 1
        old = np.array([self.kfs[k].pose for k in gone_kfs])
        self._move_map(gone, gone_kfs, old, T_keep_gone[None] @ old)
        for k in gone_kfs:
            self.kfs[k].map_id = keep
        self.maps[keep] = self.maps[keep] + gone_kfs
        self._loop_edges[keep] += self._loop_edges.pop(gone, [])
        # The verified relative pose of the two keyframes, now in one frame.
        self._loop_edges[keep].append((match.kf_id, kf.id, _inverse(self.kfs[match.kf_id].pose) @ kf.pose))
        self._fuse(kf, match)
        self.counts["merges"] += 1
        log.info("map %d merged into map %d at keyframe %d (frame %d)", gone, keep, kf.id, kf.frame)
        self._announce(T_keep_gone if gone == src else np.eye(4), keep)

    def _announce(self, C: FloatArray, map_id: int) -> None:
        """Queue a correction (T_new_old) for the tracking state; applied at the next safe point."""
        self._pending = C if self._pending is None else C @ self._pending
        self._pending_map = map_id

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        C = self._pending
        self.pose = C @ self.pose
        self._prev_pose = C @ self._prev_pose
        if self._pending_map is not None and self.map_id not in self.maps:
            self.map_id = self._pending_map  # the current map was merged into this one
        self.corrections += 1
        self.correction = C.copy()
        self._pending = None
        self._pending_map = None

    # --- relocalization -------------------------------------------------------------------------------------

    def _recover(self, pts: _StereoPoints, n_stereo: int) -> tuple[int, bool, int | None]:
        """LOST or waiting for a map: relocalize against every map, else a new map after a while."""
        p = self.params
        self._lost_frames += 1
        self.tracking = (
            TrackingState.LOST if self.maps and self.map_id >= 0 else TrackingState.NOT_INITIALIZED
        )
        if n_stereo < p.min_stereo_points:
            return 0, False, None
        match = self._relocalize(pts)
        if match is not None:
            map_id = self.kfs[match.kf_id].map_id
            old = self.pose.copy()
            self.pose = match.pose
            self._prev_pose = match.pose
            self._velocity = np.eye(4)
            self._failures = 0
            self._lost = False
            self.map_id = map_id
            self._last_kf = match.kf_id
            self._last_pids = match.point_ids
            self.tracking = TrackingState.OK
            self.counts["relocalizations"] += 1
            self.corrections += 1
            self.correction = match.pose @ _inverse(old)
            log.info("relocalized in map %d at keyframe %d (frame %d)", map_id, match.kf_id, self.frame_index)
            return len(match.point_ids), False, None
        if self._lost_frames >= p.relocalize_frames:
            if self.map_id >= 0:
                self.resets += 1
            start = self.pose if self.map_id >= 0 else np.eye(4)
            kf = self._new_map(pts, start)
            self._lost = False
            # As the odometry: the restart frame's pose is not measured (LOST); tracking resumes next frame.
            self.tracking = TrackingState.LOST if self.resets else TrackingState.OK
            return 0, True, kf
        return 0, False, None

    def _relocalize(self, pts: _StereoPoints) -> _Match | None:
        bow = self.vocab.bow(pts.words)
        all_kfs = sorted(self.kfs)
        for cand in self._candidates(bow, all_kfs, self.params.reloc_candidates, self.params.loop_min_score):
            match = self._verify(pts, cand)
            if match is not None:
                return match
        return None

    # --- map files ------------------------------------------------------------------------------------------

    def save(self, path: Path) -> None:
        """The maps to an ``.npz`` file (see the README's map file format)."""
        with self._lock:
            alive = np.flatnonzero(self.pts.alive)
            remap = np.full(len(self.pts) + 1, -1, np.int64)
            remap[alive] = np.arange(len(alive))
            kfs = sorted(self.kfs.values(), key=lambda k: k.id)
            sizes = np.array([len(k.uv) for k in kfs], np.int64)
            cat = np.concatenate
            data: dict[str, Any] = {
                "format": np.int64(MAP_FORMAT),
                "vocab_id": np.array(self.vocab.vocab_id),
                "calib": np.array(
                    [self.calib.fx, self.calib.fy, self.calib.cx, self.calib.cy, self.calib.baseline_m]
                ),
                "kf_id": np.array([k.id for k in kfs], np.int64),
                "kf_frame": np.array([k.frame for k in kfs], np.int64),
                "kf_map": np.array([k.map_id for k in kfs], np.int64),
                "kf_pose": np.array([k.pose for k in kfs]).reshape(-1, 4, 4),
                "kf_size": sizes,
                "uv": cat([k.uv for k in kfs] or [np.zeros((0, 2))]),
                "ur": cat([k.ur for k in kfs] or [np.zeros(0)]),
                "octave": cat([k.octave for k in kfs] or [np.zeros(0, np.int32)]),
                "words": cat([k.words for k in kfs] or [np.zeros((0, 4), np.uint64)]),
                "xyz": cat([k.xyz for k in kfs] or [np.zeros((0, 3))]),
                "point": cat([remap[k.point] for k in kfs] or [np.zeros(0, np.int64)]),
                "pt_pos": self.pts.pos[alive],
                "pt_words": self.pts.words[alive],
                "pt_octave": self.pts.octave[alive],
                "pt_ref_kf": self.pts.ref_kf[alive],
            }
            np.savez_compressed(Path(path), **data)

    def _load(self, path: Path) -> None:
        try:
            with np.load(path) as data:
                d = {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            raise MapFileError(f"cannot read map {path}: {exc}") from exc
        needed = {"format", "vocab_id", "kf_id", "kf_pose", "kf_size", "point", "pt_pos"}
        if not needed <= set(d):
            raise MapFileError(f"{path}: not a map file (missing {sorted(needed - set(d))})")
        if int(d["format"]) != MAP_FORMAT:
            raise MapFileError(f"{path}: map format {int(d['format'])}, expected {MAP_FORMAT}")
        if str(d["vocab_id"]) != self.vocab.vocab_id:
            raise MapFileError(
                f"{path}: built with vocabulary {d['vocab_id']}, this one is {self.vocab.vocab_id}"
            )
        n_pts = len(d["pt_pos"])
        self.pts.add(d["pt_pos"], d["pt_words"], d["pt_octave"].astype(np.int32), -1)
        self.pts.ref_kf[:] = d["pt_ref_kf"]
        self.pts.first_kf[:] = -1000
        offsets = np.r_[0, np.cumsum(d["kf_size"])]
        for i, kf_id in enumerate(d["kf_id"].tolist()):
            a, b = int(offsets[i]), int(offsets[i + 1])
            map_id = int(d["kf_map"][i])
            self.maps.setdefault(map_id, [])
            self._loop_edges.setdefault(map_id, [])
            kf = _Keyframe(
                kf_id,
                int(d["kf_frame"][i]),
                map_id,
                d["kf_pose"][i].copy(),
                d["uv"][a:b].copy(),
                d["ur"][a:b].copy(),
                d["octave"][a:b].astype(np.int32),
                d["words"][a:b].copy(),
                d["xyz"][a:b].copy(),
                d["point"][a:b].astype(np.int64),
                self.vocab.bow(d["words"][a:b]),
            )
            self.kfs[kf_id] = kf
            self.maps[map_id].append(kf_id)
            for idx, pid in enumerate(kf.point.tolist()):
                if 0 <= pid < n_pts:
                    self.pts.obs[pid][kf_id] = idx
        self._next_kf = max(self.kfs, default=-1) + 1
        self._next_map = max(self.maps, default=-1) + 1
        self.map_id = -1  # localize in it first
        self.frame_index = -1
        log.info("map file %s: %d keyframes, %d points, %d maps", path, len(self.kfs), n_pts, len(self.maps))
