"""Stereo visual odometry on rectified pairs, in the spirit of StereoScan (Geiger, Ziegler and Stiller 2011).

Per frame ``t`` (both images rectified with :class:`~groundmap.stereo.rectify.StereoRectification`):

1. **Features with bucketing**: the strongest Shi-Tomasi corner of every image bucket of ``left_t`` (ground
   seen close up is textured everywhere; bucketing spreads features over the whole image, which conditions
   the motion far better than many features in one patch). On wide images the corner score is computed on a
   pyramid level (``detect_max_width_px``) and the corners mapped back to full resolution. Thresholds are
   relative to each region of the image (a dark frame still gives features). Features are **tracks**: a new
   keyframe keeps the inlier tracks measured in it (id, age, strength, residual; one per bucket, plus a far one)
   and detects new corners only in the buckets none of them holds.
2. **Stereo matching** ``left_t -> right_t`` by KLT from the left image warped onto the right one by the last
   keyframe's ground-plane homography (the ground is sheared between the two views), seeded where that plane
   puts each feature (the disparity-versus-row line before there is a plane), and checked against the epipolar
   constraint (same row). Matches are triangulated and a ground plane is fitted. The plane's warps and seeds are
   used only while most features lie on it (a rover; not a car's view of facades, where new corners are seeded
   by the nearest track's disparity).
3. **Temporal matching, circular check**: the keyframe's stereo matches are tracked ``left_key -> left_t`` and
   ``right_key -> right_t``, seeded by projecting their 3D points with the predicted motion, from keyframe
   images pre-warped by the ground-plane homography of that motion (the ground patches deform as the camera
   approaches them); a track survives when its two ends at ``t`` lie on one rectified row with positive
   disparity (and, with ``temporal_back_check``, when the left track maps back onto where it came from). So every
   correspondence closes the loop left_key -> right_key -> right_t -> left_t. While the last prediction was good
   to a fraction of the KLT window (``klt_single_level_seed_px``), KLT runs on the full-resolution level alone,
   and only the windows it reads are warped (``_warped_windows``).
4. **Motion**: RANSAC (``cv2.solvePnPRansac``, AP3P minimal solver) on keyframe 3D points against their
   ``left_t`` pixels, then Gauss-Newton with Huber weights on the reprojection error in **both** images
   (StereoScan's objective), inliers re-selected after refinement, then a two-view stereo bundle adjustment
   (motion and points together in all four images: the keyframe's stereo noise is not taken for truth, which
   removes a pitch bias). After a jolt (measured rotation far from the prediction) tracking runs once more
   from the measured motion. The keyframe is kept until its features moved ``keyframe_min_flow_frac`` of the
   image width.

Failure behaviour (documented in docs/odometry.md): when a frame has too few inliers, too large a residual or
an implausible speed (blank or textureless image, motion blur, occlusion), the motion comes from the external
odometry trajectory if one was given and covers the stamps, else from the constant-velocity model (the last
good motion, scaled to this frame's ``dt``; its rotation replaced by the rotation prior when ``update`` got one,
e.g. the gyro's); the step is flagged ``PREDICTED``, and ``LOST`` once more than
``max_predicted_frames`` frames in a row were predicted. A stamp gap longer than ``gap_factor`` nominal periods
(a dropped frame) is flagged ``gap`` and the motion model used to seed tracking is scaled by ``dt``.
Frames never raise for image content; only malformed inputs (shape, dtype, stamps going back) raise.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt
from scipy.ndimage import distance_transform_edt

from groundmap import native
from groundmap.errors import InputError
from groundmap.geometry import FloatArray, OutOfRange, Trajectory, check_transform, invert
from groundmap.odometry.features import Pyramid, detect_scored, klt, klt_where
from groundmap.odometry.gyro import GyroConfig
from groundmap.odometry.health import Failure, FallbackReason, motion_information, motion_sigmas, reason_code
from groundmap.odometry.motion import (
    apply,
    average_motion,
    project_stereo,
    ransac_pnp,
    refine_stereo,
    refine_two_view,
    scale_motion,
    stereo_residuals,
    triangulate,
)
from groundmap.odometry.window import SlidingWindowBA, WindowConfig
from groundmap.stereo.rectify import StereoRectification


class OdometryStatus(StrEnum):
    """How trustworthy a step's pose is."""

    OK = "ok"  # motion measured from the images
    PREDICTED = "predicted"  # images failed; motion from external odometry or the constant-velocity model
    LOST = "lost"  # images failed for more than max_predicted_frames frames in a row (pose is a guess)


class MotionSource(StrEnum):
    """Where a step's motion came from."""

    INITIAL = "initial"  # the first frame: the world origin
    VISUAL = "visual"
    EXTERNAL = "external"  # relative motion of the external odometry trajectory
    CONSTANT_VELOCITY = "constant_velocity"  # the last motion, scaled to this step's dt
    GYRO = "gyro"  # the rotation prior (the gyro's) with the constant-velocity model's displacement
    NONE = "none"  # nothing to predict from yet: the vehicle is assumed to stand still


@dataclass(frozen=True)
class OdometryConfig:
    """Tuning of :class:`StereoOdometry`. Defaults suit 0.3-2 MP ground-facing stereo at 5-30 Hz."""

    bucket_px: int = 16  # one feature per bucket_px x bucket_px square of the left image
    # the corner score is computed on the first pyramid level at most this wide (features are mapped back to full
    # resolution, where KLT refines them): at 1600 px it costs 30-50 ms on the full image and 4 ms on the 800 px one
    detect_max_width_px: int = 1000
    border_px: int = 8
    # absolute Shi-Tomasi floor: rejects blank and uniform images (score 0). Not a texture threshold any more: the
    # score scales with contrast^2 (a frame at 10 % exposure peaks at 1e-4, the old absolute threshold), so what is
    # "texture" is decided relative to the image (quality) and to each region of it (local_quality)
    min_eigen: float = 1e-7
    # relative to the image's strongest corner (0: off; the old 0.002 rejected regions ~20x lower in contrast than
    # the brightest, e.g. a facade in shadow beside a sunlit one: the local test judges each region by its own)
    quality: float = 0.0
    local_quality: float = 0.02  # relative to the strongest corner within local_region_frac of the image width
    local_region_frac: float = 0.125
    # tracks across keyframes: a new keyframe keeps the current frame's inlier tracks (their identity, age, 3D point
    # and both current pixels, already a stereo match) and detects and stereo-matches corners only in the buckets
    # no kept track holds; per bucket the longest-lived, then strongest, well-fitting track is kept
    carry_tracks: bool = True
    # how a carried track's disparity is measured in its new keyframe: "tracked" (its two temporal tracks' ends,
    # already a stereo match: no stereo KLT), "rematch" (one-level stereo KLT from its left pixel, seeded at the
    # tracked right one) or "ground" (rematch while the ground plane dominates the view, else tracked). Measured:
    # rover grass-to-paved 15 s 0.0100 deg/m with rematch = re-detection, 0.0119 tracked; car road 10 s 0.0013
    # tracked, 0.0017 rematch (re-detection 0.0027)
    carry_stereo: str = "ground"
    # ... plus, per bucket, the best far track (depth > far_depth_baselines baselines; disparity < fx / this):
    # far points fix the rotation, near ones the translation
    far_depth_baselines: float = 50.0
    # the ground-plane warps are used only while at least this fraction of the keyframe's features lie on the
    # fitted plane (disparity within plane_tol_px + 5 % of the plane's): a down-looking rover, not a car's view of
    # facades and far structure, where the warps would distort most windows
    warp_min_plane_frac: float = 0.5
    plane_tol_px: float = 1.0
    klt_window_px: int = 7  # small windows: less of the ground relief's changing appearance in each (measured 5-11)
    klt_levels: int = 5  # pyramid levels above the image when there is no prediction to seed KLT
    klt_seeded_levels: int = 1  # ... and when the motion model / disparity line seeds it (a few px off)
    # KLT on the full-resolution level alone (no pyramid) while the last prediction was this good (90th percentile
    # px: the motion model's for tracking, the ground plane's for stereo matching), i.e. within the basin of a
    # klt_window_px window; a jolt beyond it sends the next frame back to klt_seeded_levels (0: never)
    klt_single_level_seed_px: float = 3.0
    # windowed bundle adjustment over the last window_keyframes keyframes (0: off, two-view adjustment only)
    window_keyframes: int = 0
    window_iterations: int = 5  # Levenberg-Marquardt iterations per keyframe
    symmetric: bool = False  # also fit the motion backwards (points of t into t-1) and average both fits
    # Track right -> left after each stereo match, and each current left track back into the keyframe, and drop
    # the ones that miss by max_fb_error_px. On ground texture the same-row test, RANSAC and the four-image inlier
    # test reject what these would, but on a repeated pattern (the car street's window grid, fences, tiles, crop
    # rows) KLT locks onto the neighbouring copy consistently in both images, so the circular check holds and
    # RANSAC takes the wrong matches: without the back checks the street drifts 2.7 % / 0.029 deg/m, with both
    # 0.061 % / 0.0009, for +12-18 % odometry CPU (docs/odometry.md "Repeated texture").
    stereo_back_check: bool = True
    temporal_back_check: bool = True
    max_epipolar_px: float = 1.0  # |v_left - v_right| allowed for a stereo match (rectified)
    min_disparity_px: float = 0.5
    max_fb_error_px: float = 1.0  # forward-backward KLT error allowed
    ransac_reproj_px: float = 2.0
    ransac_iterations: int = 100
    ransac_confidence: float = 0.999
    inlier_px: float = 1.0  # per-image reprojection error (after refinement) for a final inlier
    huber_px: float = 1.0
    min_inliers: int = 25
    max_rms_px: float = 1.5
    max_speed_mps: float = 15.0
    max_turn_radps: float = 3.0
    gap_factor: float = 1.8  # a step longer than this many nominal periods is a gap (dropped frames)
    max_predicted_frames: int = 10
    # keep the keyframe while its features moved less than this fraction of the image width (median; 25 px at 640 px
    # wide, 62.5 px at 1600: the same angle of view, so the same two-frame keyframes at 7.5 Hz and 0.8 m/s)
    keyframe_min_flow_frac: float = 0.0390625
    # ... and at least this fraction of them are inliers (0.6 before tracks: on the car street a third of the
    # features leave the view or the image each frame, so 0.6 made every frame a keyframe; 0.4: 18 % less CPU,
    # rover unchanged, its ratio is ~0.75)
    keyframe_inlier_ratio: float = 0.4
    retrack_deg: float = 0.3  # track again from the measured motion when it turned this far from the prediction
    # A step measured with fewer inliers than this fraction of the median of the last 5 measured steps' is searched
    # again from two other seeds, the motion model without its rotation (a turn that ended) and none at all (full
    # pyramid), and the hypothesis with the most inliers kept: without a gyro, on a repeated pattern, a seed a turn
    # away locks KLT onto the neighbouring copies and a small consistent wrong set passes RANSAC (docs/odometry.md
    # "Weak consensus"). 0: never.
    weak_inlier_ratio: float = 0.5
    # ... and so is a step whose speed differs from the motion model's by more than this acceleration allows (m/s^2;
    # 2 g: beyond any ground vehicle's, far beyond the estimate's noise); hypotheses within it are preferred, and
    # when none is, turns of these many degrees about the vehicle's up axis seed more (0: no such test)
    max_accel_mps2: float = 20.0
    # ... plus the model's speed times this much clock error of a frame's stamp (KITTI raw's camera stamps jitter by
    # several ms; at 25 m/s, 10 ms is 0.25 m, more than the 2 g term's 0.2 m at 10 Hz)
    stamp_jitter_ms: float = 10.0
    turn_sweep_deg: tuple[float, ...] = (-3.0, -1.5, 1.5, 3.0)
    two_view_ba: bool = True  # refine motion and the keyframe's points together in all four images
    ground_warp: bool = True  # track from keyframe images pre-warped by the predicted ground-plane homography
    stereo_warp: bool = True  # stereo-match from the left image warped onto the right by the ground plane
    gyro: GyroConfig = field(default_factory=GyroConfig)  # the IMU's gyro as the rotation prior (the pipeline's)
    # one-level KLT and the KLT windows' warp maps in the compiled core (native/src/odometry_kernels.cpp: OpenCV's
    # LK without the whole-image copies and derivatives it repeats in every call, the maps without numpy's
    # temporaries; both give the same bits as the OpenCV / numpy code, tests/test_odometry_native.py); False: that
    # code for every call
    native_klt: bool = True
    # refine_stereo and the two-view adjustment in the compiled core: the same algorithm, equal to ~1e-15 but not
    # bit for bit (numpy sums through BLAS in another order): poses move by rounding, the regression fixtures hold
    # within their tolerances (tests/test_regression_outputs.py); ~0.83x the odometry's CPU at 1600x1200
    # (docs/odometry.md); False: the numpy code
    native_refine: bool = True

    def __post_init__(self) -> None:
        positive = (
            "bucket_px",
            "klt_window_px",
            "min_disparity_px",
            "max_fb_error_px",
            "ransac_reproj_px",
            "ransac_iterations",
            "inlier_px",
            "huber_px",
            "max_rms_px",
            "max_speed_mps",
            "max_turn_radps",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(f"odometry config: {name} must be > 0, got {getattr(self, name)!r}")
        if self.min_inliers < 6:
            raise InputError(f"odometry config: min_inliers must be >= 6 (RANSAC needs them), got {self.min_inliers}")
        if self.gap_factor <= 1.0:
            raise InputError(f"odometry config: gap_factor must be > 1, got {self.gap_factor}")
        if min(self.klt_levels, self.klt_seeded_levels, self.max_predicted_frames, self.border_px) < 0:
            raise InputError(
                "odometry config: klt_levels, klt_seeded_levels, max_predicted_frames and border_px must be >= 0"
            )
        if self.carry_stereo not in ("tracked", "rematch", "ground"):
            raise InputError(
                f"odometry config: carry_stereo must be 'tracked', 'rematch' or 'ground', got {self.carry_stereo!r}"
            )
        if self.window_keyframes < 0 or (0 < self.window_keyframes < 2):
            raise InputError(f"odometry config: window_keyframes must be 0 (off) or >= 2, got {self.window_keyframes}")
        if self.detect_max_width_px < 1 or self.klt_single_level_seed_px < 0 or self.keyframe_min_flow_frac < 0:
            raise InputError(
                "odometry config: detect_max_width_px must be >= 1, klt_single_level_seed_px and "
                "keyframe_min_flow_frac >= 0"
            )


@dataclass(frozen=True, eq=False)
class OdometryStep:
    """The result of one :meth:`StereoOdometry.update`.

    world_from_vehicle: (4, 4) float64 pose (world = vehicle frame at the first frame).
    previous_from_current: (4, 4) float64 vehicle motion since the previous frame (``p_prev = M @ p_cur``).
    """

    t_ns: int
    world_from_vehicle: FloatArray
    previous_from_current: FloatArray
    status: OdometryStatus
    source: MotionSource
    dt_s: float
    gap: bool  # the step spans more than gap_factor nominal periods (dropped frames / stamp gap)
    n_features: int  # stereo-matched features of this frame (tracked into the next one)
    n_matches: int  # temporal matches that passed the circular check
    n_inliers: int
    rms_px: float  # reprojection RMS of the inliers over both images (NaN when not measured)
    reason: str = ""  # why the images were not used, when they were not
    fallback: FallbackReason = FallbackReason.NONE  # ... as a code (what run.json counts)
    # (6, 6) Gauss-Newton information of the measured motion (rectified left frame, (omega rad, v m), unit pixel
    # noise; odometry.health.motion_information); None when the motion was not measured from the images
    information: FloatArray | None = None
    # angle between the rotation prior given to update() (the gyro's) and the measured rotation (NaN: no prior,
    # or no measured motion)
    prior_error_deg: float = float("nan")
    # its first measurement had a weak consensus and it was tracked again from other seeds (weak_inlier_ratio)
    searched_again: bool = False

    @property
    def sigmas(self) -> tuple[float, float]:
        """(rotation deg, translation m) standard deviation of the motion along its worst direction (NaN: not
        measured), from ``information`` and ``rms_px``."""
        if self.information is None:
            return float("nan"), float("nan")
        return motion_sigmas(self.information, self.rms_px)


@dataclass(frozen=True, eq=False)
class _Tracks:
    """Features with an identity: per track (N,) arrays, pixels and points in one frame (rectified left)."""

    track_id: npt.NDArray[np.int64]
    uv_left: npt.NDArray[np.float32]  # (N, 2)
    uv_right: npt.NDArray[np.float32]  # (N, 2)
    X: FloatArray  # (N, 3) m
    age: npt.NDArray[np.int32]  # keyframes the track has been measured in
    strength: npt.NDArray[np.float32]  # corner score at detection over the median of its image (contrast-free)
    residual_px: npt.NDArray[np.float32]  # largest per-image reprojection error at its last step (0: new)


def _no_tracks() -> _Tracks:
    return _Tracks(
        np.zeros(0, np.int64),
        np.zeros((0, 2), np.float32),
        np.zeros((0, 2), np.float32),
        np.zeros((0, 3)),
        np.zeros(0, np.int32),
        np.zeros(0, np.float32),
        np.zeros(0, np.float32),
    )


@dataclass
class _Frame:
    t_ns: int
    left: Pyramid
    right: Pyramid
    tracks: _Tracks = field(default_factory=_no_tracks)  # the keyframe's stereo features
    plane: tuple[FloatArray, float] | None = None  # ground plane n . X = d fitted to X (rectified left frame)
    plane_ok: bool = False  # enough of the features lie on the plane for the ground warps (warp_min_plane_frac)
    carried: _Tracks | None = None  # the keyframe's tracks measured in this frame (inliers), for the next keyframe

    @property
    def uv_left(self) -> npt.NDArray[np.float32]:
        return self.tracks.uv_left

    @property
    def uv_right(self) -> npt.NDArray[np.float32]:
        return self.tracks.uv_right

    @property
    def X(self) -> FloatArray:  # noqa: N802 (a point array, named as in the geometry)
        return self.tracks.X


def _nearest_disparity(tr: _Tracks, pts: npt.NDArray[np.float32], bucket_px: int) -> npt.NDArray[np.float32]:
    """(N,) ``u_left - u_right`` (px) of the track nearest to each of ``pts``, looked up on the
    bucket grid (each empty cell takes its nearest filled cell: a distance transform, no per-point search)."""
    cell = np.maximum((tr.uv_left // bucket_px).astype(np.int64), 0)
    qc = np.maximum((pts // bucket_px).astype(np.int64), 0)
    rows = int(max(cell[:, 1].max(), qc[:, 1].max())) + 1
    cols = int(max(cell[:, 0].max(), qc[:, 0].max())) + 1
    grid = np.zeros((rows, cols), np.float32)
    filled = np.zeros((rows, cols), bool)
    grid[cell[:, 1], cell[:, 0]] = tr.uv_left[:, 0] - tr.uv_right[:, 0]
    filled[cell[:, 1], cell[:, 0]] = True
    _, (ir, ic) = distance_transform_edt(~filled, return_indices=True)
    out: npt.NDArray[np.float32] = grid[ir, ic][qc[:, 1], qc[:, 0]]
    return out


def _fields(t: _Tracks) -> tuple[npt.NDArray[Any], ...]:
    return (t.track_id, t.uv_left, t.uv_right, t.X, t.age, t.strength, t.residual_px)


class PoseSource(Protocol):
    """Poses of another odometry (a :class:`Trajectory`, or the stream received so far)."""

    def interpolate_with_mask(
        self, t_query_ns: npt.ArrayLike, out_of_range: OutOfRange = ...
    ) -> tuple[FloatArray, npt.NDArray[np.bool_]]: ...


class StereoOdometry:
    """Frame-to-frame stereo visual odometry (see the module docstring for the method and failure behaviour).

    rectification: the rig's rectification (images passed to :meth:`update` are already rectified with it).
    vehicle_from_left: (4, 4) the raw left camera's pose in the vehicle frame (``Rig.vehicle_from_left``).
    external_odometry: optional trajectory ``world_from_vehicle`` (any world) whose relative motion replaces
    the constant-velocity model when the images fail.
    """

    def __init__(
        self,
        rectification: StereoRectification,
        vehicle_from_left: npt.ArrayLike | None = None,
        config: OdometryConfig | None = None,
        *,
        external_odometry: PoseSource | None = None,
    ) -> None:
        self.rect = rectification
        self.config = config or OdometryConfig()
        self._native_klt = self.config.native_klt and native.available()  # the compiled kernels (else OpenCV / numpy)
        self._native_refine = self.config.native_refine and native.available()
        V = np.eye(4) if vehicle_from_left is None else check_transform(vehicle_from_left, "vehicle_from_left")
        # vehicle <- raw left <- rectified left
        self._vehicle_from_rect = V @ invert(rectification.rect_from_left)
        self._rect_from_vehicle = invert(self._vehicle_from_rect)
        self.external_odometry = external_odometry
        self._K = np.asarray(rectification.K_rect, dtype=np.float64)
        self._B = float(rectification.baseline_m)
        self._doffs = float(getattr(rectification, "doffs_px", 0.0))
        self._prev: _Frame | None = None
        self._prev_from_key = np.eye(4)  # rectified-left motion from the keyframe to the previous frame
        self._key: _Frame | None = None
        self._key_pose = np.eye(4)
        self._last_flow_px = 0.0
        # 90th percentile px between where the last measured step put the keyframe's features (left image) and
        # where the motion model had predicted them; and between the last stereo matches and their plane seeds
        self._seed_err_px = float("inf")
        self._stereo_seed_err_px = float("inf")
        w = int(rectification.size_px[0])
        self._detect_level = 0  # the pyramid level the corner score is computed on
        while (w >> self._detect_level) > self.config.detect_max_width_px:
            self._detect_level += 1
        self._velocity: tuple[FloatArray, float] | None = None  # (cur_from_prev in rect frame, dt_s)
        self._disp_line: tuple[float, float] | None = None  # disparity ~ a * v + b
        self._next_track_id = 0
        self._window: SlidingWindowBA | None = None  # the windowed adjustment over the keyframes (window_keyframes)
        self._n_keyframes = 0
        self._periods: list[float] = []
        self._n_predicted = 0
        self._pose = np.eye(4)
        self._t: list[int] = []
        self._poses: list[FloatArray] = []
        self.steps: list[OdometryStep] = []
        self._last_information: FloatArray | None = None  # of the last motion _visual measured
        self._inlier_history: list[int] = []  # inliers of the last measured steps (the weak-consensus test)

    # ----------------------------------------------------------------- public
    def update(
        self,
        t_ns: int,
        left_rect_gray: npt.ArrayLike,
        right_rect_gray: npt.ArrayLike,
        *,
        rotation_prior_left: npt.ArrayLike | None = None,
    ) -> OdometryStep:
        """Process one rectified pair. Images: (H, W) uint8 gray (or (H, W, 3) uint8 RGB, converted).

        ``rotation_prior_left``: optional (3, 3) rotation ``previous_from_current`` of the raw left camera (the
        frame ``vehicle_from_left`` places) since the previous pair, e.g. the gyro's integrated between the two
        stamps; it replaces the motion model's rotation in the prediction that seeds tracking (the motion
        model's displacement is kept). Returns the step (pose, motion, health). Raises InputError only for
        malformed input.
        """
        t_ns = int(t_ns)
        left = self._gray(left_rect_gray, "left_rect_gray")
        right = self._gray(right_rect_gray, "right_rect_gray")
        cfg = self.config
        frame = _Frame(
            t_ns,
            Pyramid.build(left, cfg.klt_window_px, cfg.klt_levels),
            Pyramid.build(right, cfg.klt_window_px, cfg.klt_levels),
        )
        prev, key = self._prev, self._key
        if prev is not None and t_ns <= prev.t_ns:
            raise InputError(
                f"odometry: stamp {t_ns} ns is not after the previous frame's {prev.t_ns} ns; "
                "feed pairs in time order without duplicates"
            )
        if prev is None or key is None:
            self._make_key(frame, self._pose)
            step = OdometryStep(
                t_ns,
                self._pose.copy(),
                np.eye(4),
                OdometryStatus.OK,
                MotionSource.INITIAL,
                0.0,
                False,
                frame.X.shape[0],
                0,
                0,
                float("nan"),
            )
            return self._commit(step, frame, np.eye(4))
        dt = (t_ns - prev.t_ns) * 1e-9
        nominal = float(np.median(self._periods)) if self._periods else None
        gap = nominal is not None and dt > cfg.gap_factor * nominal
        step_guess = self._predict(dt)
        prior = self._rotation_prior(rotation_prior_left)
        if prior is not None:
            step_guess = self._with_rotation(step_guess, prior)  # the prior's rotation, the model's displacement
        self._last_information = None
        cur_from_key, n_matches, n_inliers, rms, reason, tracks = self._visual(
            key, frame, step_guess @ self._prev_from_key, dt + (prev.t_ns - key.t_ns) * 1e-9
        )
        if cur_from_key is None and key is not prev:
            # the keyframe is too far behind: start a new one at the previous frame and try again
            self._make_key(prev, self._poses[-1])
            key = prev
            cur_from_key, n_matches, n_inliers, rms, reason, tracks = self._visual(key, frame, step_guess, dt)
        if cur_from_key is None and self._velocity is not None:
            # the motion model misled the seeded search (a jolt): search again unseeded, full pyramid
            cur_from_key, n_matches, n_inliers, rms, reason, tracks = self._visual(
                key, frame, np.eye(4), dt + (prev.t_ns - key.t_ns) * 1e-9, seeded=False
            )
        guess_used = step_guess @ self._prev_from_key
        if cur_from_key is not None and cfg.retrack_deg > 0 and _angle_deg(cur_from_key, guess_used) > cfg.retrack_deg:
            # the motion was far from the prediction (a jolt): the seeds and the ground warp were off, so track
            # once more from the measured motion and keep that when it explains more of the matches
            information = self._last_information
            again = self._visual(key, frame, cur_from_key, dt + (prev.t_ns - key.t_ns) * 1e-9)
            if again[0] is not None and again[2] >= n_inliers:
                cur_from_key, n_matches, n_inliers, rms, reason, tracks = again
            else:
                self._last_information = information
        searched_again = cur_from_key is not None and (
            self._weak(n_inliers) or not self._plausible(cur_from_key, step_guess, dt)
        )
        if searched_again:
            cur_from_key, n_matches, n_inliers, rms, reason, tracks = self._search_again(
                key, frame, step_guess, dt, dt + (prev.t_ns - key.t_ns) * 1e-9,
                (cur_from_key, n_matches, n_inliers, rms, reason, tracks),
            )  # fmt: skip
        if cur_from_key is not None:
            self._inlier_history = [*self._inlier_history[-4:], n_inliers]
            cur_from_prev = cur_from_key @ invert(self._prev_from_key)
            source, status = MotionSource.VISUAL, OdometryStatus.OK
            self._n_predicted = 0
            self._velocity = (cur_from_prev, dt)
            frame.carried = tracks
            self._pose = self._key_pose @ self._vehicle_motion(invert(cur_from_key))
            min_flow_px = cfg.keyframe_min_flow_frac * self.rect.size_px[0]
            promote = n_inliers < cfg.keyframe_inlier_ratio * key.X.shape[0] or self._last_flow_px >= min_flow_px
        else:
            cur_from_prev, source = self._fallback(prev.t_ns, t_ns, dt)
            if prior is not None and source in (MotionSource.CONSTANT_VELOCITY, MotionSource.NONE):
                cur_from_prev, source = step_guess, MotionSource.GYRO  # the measured rotation beats the model's
            self._seed_err_px = float("inf")  # no measured motion to trust the prediction by
            self._n_predicted += 1
            status = OdometryStatus.LOST if self._n_predicted > cfg.max_predicted_frames else OdometryStatus.PREDICTED
            self._pose = self._pose @ self._vehicle_motion(invert(cur_from_prev))
            cur_from_key = cur_from_prev
            promote = True
        if not gap:
            self._periods = [*self._periods[-19:], dt]
        n_key_features = key.X.shape[0]
        measured = source is MotionSource.VISUAL
        prior_error = _angle_deg(cur_from_prev, _rotation4(prior)) if prior is not None and measured else float("nan")
        if promote:
            refined = self._make_key(frame, self._pose)
            if cfg.window_keyframes > 0 and source is MotionSource.VISUAL:
                # the window moved this keyframe: the step is what brings the previous pose to the refined one
                self._pose = refined
                cur_from_prev = self._rect_from_vehicle @ invert(refined) @ self._poses[-1] @ self._vehicle_from_rect
            cur_from_key = np.eye(4)
        step = OdometryStep(
            t_ns,
            self._pose.copy(),
            self._vehicle_motion(invert(cur_from_prev)),
            status,
            source,
            dt,
            bool(gap),
            n_key_features,
            n_matches,
            n_inliers,
            rms,
            reason,
            reason_code(reason) if not measured else FallbackReason.NONE,
            self._last_information if measured else None,
            prior_error,
            searched_again,
        )
        return self._commit(step, frame, cur_from_key)

    def _rotation_prior(self, rotation_prior_left: npt.ArrayLike | None) -> FloatArray | None:
        """The prior ``previous_from_current`` of the raw left camera as ``cur_from_prev`` of the rectified left
        frame (the frame tracking works in), or None."""
        if rotation_prior_left is None:
            return None
        R = np.asarray(rotation_prior_left, dtype=np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise InputError(f"odometry: rotation_prior_left must be a (3, 3) rotation matrix, got {R.tolist()!r}")
        rect_from_left = np.asarray(self.rect.rect_from_left, dtype=np.float64)[:3, :3]
        out: FloatArray = rect_from_left @ R.T @ rect_from_left.T
        return out

    def result(self) -> Trajectory:
        """The trajectory ``world_from_vehicle`` of every frame so far (world = vehicle at the first frame)."""
        if not self._t:
            raise InputError("odometry: no frame has been processed yet; call update() first")
        return Trajectory(np.asarray(self._t, dtype=np.int64), np.stack(self._poses))

    # ----------------------------------------------------------------- steps
    def _commit(self, step: OdometryStep, frame: _Frame, cur_from_key: FloatArray) -> OdometryStep:
        self._prev = frame
        self._prev_from_key = cur_from_key
        self._t.append(step.t_ns)
        self._poses.append(step.world_from_vehicle)
        self.steps.append(step)
        return step

    def _gray(self, img: npt.ArrayLike, name: str) -> npt.NDArray[np.uint8]:
        a = np.asarray(img)
        w, h = self.rect.size_px
        if a.ndim == 3 and a.shape[2] == 3:
            a = cv2.cvtColor(np.ascontiguousarray(a, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
        if a.ndim != 2 or a.shape != (h, w):
            raise InputError(f"odometry: {name} must be a rectified ({h}, {w}) gray image, got shape {a.shape}")
        if a.dtype != np.uint8:
            raise InputError(f"odometry: {name} must be uint8, got {a.dtype}")
        return np.ascontiguousarray(a)

    def _vehicle_motion(self, rect_a_from_b: FloatArray) -> FloatArray:
        """A motion between two rectified-left frames, expressed between the matching vehicle frames."""
        return self._vehicle_from_rect @ rect_a_from_b @ self._rect_from_vehicle

    def _make_key(self, frame: _Frame, world_from_vehicle: FloatArray) -> FloatArray:
        """Make ``frame`` the keyframe; returns its pose, refined by the windowed adjustment when that is on."""
        linked = frame.carried is not None  # measured from the last keyframe: shares its tracks
        if frame.X.shape[0] == 0:
            self._stereo_features(frame)
        self._key = frame
        self._key_pose = world_from_vehicle.copy()
        if self.config.window_keyframes > 0:
            self._key_pose = self._refine_window(frame, world_from_vehicle, linked)
        return self._key_pose.copy()

    def _refine_window(self, frame: _Frame, world_from_vehicle: FloatArray, linked: bool) -> FloatArray:
        """Add the keyframe to the fixed-lag window, adjust the window, and return the keyframe's refined pose.

        The window's world is the rectified left camera's frame at the world origin; its poses are
        ``camera_from_world`` of the rectified left camera. A keyframe not linked to the last one by tracks (after
        a fallback, or the first) starts a new window: nothing would tie it to the old ones.
        """
        cfg = self.config
        if self._window is None or not linked:
            fx, fy, cx, cy = self._K[0, 0], self._K[1, 1], self._K[0, 2], self._K[1, 2]
            self._window = SlidingWindowBA(
                fx, fy, cx, cy, self._B, WindowConfig(keyframes=cfg.window_keyframes, iterations=cfg.window_iterations)
            )
        cam_from_world = invert(self._rect_from_vehicle @ world_from_vehicle @ self._vehicle_from_rect)
        tr = frame.tracks
        shift = np.asarray([self._doffs, 0.0], np.float32)  # the window's right camera has no principal offset
        self._window.add_keyframe(self._n_keyframes, cam_from_world, tr.track_id, tr.uv_left, tr.uv_right - shift)
        refined = self._window.optimize().get(self._n_keyframes, cam_from_world)
        self._n_keyframes += 1
        out: FloatArray = self._vehicle_from_rect @ invert(refined) @ self._rect_from_vehicle
        return out

    def _stereo_features(self, frame: _Frame) -> None:
        """The keyframe's stereo features: the carried tracks one per bucket, new corners in the empty buckets."""
        cfg = self.config
        w, h = (int(x) for x in self.rect.size_px)
        nb_r, nb_c = h // cfg.bucket_px, w // cfg.bucket_px
        kept = _no_tracks()
        occupied: npt.NDArray[np.bool_] | None = None
        plane, plane_ok = (self._key.plane, self._key.plane_ok) if self._key is not None else (None, False)
        carried = frame.carried if cfg.carry_tracks and frame.carried is not None else _no_tracks()
        if carried.track_id.size:
            kept, occupied = self._select_tracks(carried, nb_r, nb_c)
            if kept.X.shape[0] >= 10:  # this frame's own plane, for the stereo warp of the new corners
                plane = fit_ground_plane(kept.X)
                plane_ok = plane is not None and self._plane_frac(kept, plane) >= cfg.warp_min_plane_frac
            if cfg.carry_stereo == "rematch" or (cfg.carry_stereo == "ground" and plane_ok):
                kept = self._rematch(frame, kept, plane if plane_ok else None)
        region = max(1, round(cfg.local_region_frac * w / cfg.bucket_px))
        pts, strength = detect_scored(
            frame.left.image,
            cfg.bucket_px,
            max(cfg.border_px, 1),
            cfg.min_eigen,
            cfg.quality,
            self._detect_level,
            local_quality=cfg.local_quality,
            region_buckets=region,
            occupied=occupied,
        )
        new = self._stereo_match(frame, pts, strength, plane if plane_ok else None, kept)
        tracks = _Tracks(*(np.concatenate([a, b]) for a, b in zip(_fields(kept), _fields(new), strict=True)))
        frame.tracks = tracks
        if tracks.X.shape[0] >= 10:
            d = tracks.uv_left[:, 0] - tracks.uv_right[:, 0] + self._doffs
            A = np.stack([tracks.uv_left[:, 1], np.ones(d.size, np.float32)], axis=1).astype(np.float64)
            coef, *_ = np.linalg.lstsq(A, d.astype(np.float64), rcond=None)
            self._disp_line = (float(coef[0]), float(coef[1]))
        frame.plane = fit_ground_plane(tracks.X)
        frame.plane_ok = frame.plane is not None and self._plane_frac(tracks, frame.plane) >= cfg.warp_min_plane_frac

    def _stereo_match(
        self,
        frame: _Frame,
        pts: npt.NDArray[np.float32],
        strength: npt.NDArray[np.float32],
        plane: tuple[FloatArray, float] | None,
        kept: _Tracks,
    ) -> _Tracks:
        """New tracks: left corners ``pts`` matched into the right image and triangulated.

        Seeds: the ground plane where it dominates the view; else the disparity of the nearest kept track (the
        scene's depth varies smoothly over most of the image, so one pyramid level above the image suffices
        instead of a full unseeded pyramid search: a third of the stereo KLT cost on the car street); with
        neither, the full pyramid.
        """
        cfg = self.config
        if pts.shape[0] == 0:
            return _no_tracks()
        guess = pts.copy()
        levels = cfg.klt_levels
        if plane is None and kept.track_id.size >= 10:
            guess[:, 0] -= _nearest_disparity(kept, pts, cfg.bucket_px)
            levels = cfg.klt_seeded_levels + 1  # a new corner may sit on a nearer object than its neighbours
        elif self._disp_line is not None and plane is not None:
            # the disparity line is the ground's: a seed only where the ground dominates the view
            a, b = self._disp_line
            guess[:, 0] -= (np.maximum(a * pts[:, 1] + b, 0.0) - self._doffs).astype(np.float32)
            levels = cfg.klt_seeded_levels
        if cfg.stereo_warp and plane is not None and self._disp_line is not None:
            # the ground looks sheared from the right camera: match from the left image warped onto the right
            # one by the last keyframe's ground plane (it moves little between frames)
            H = stereo_homography(plane[0], plane[1], self._K, self._B, self._doffs)
            if self._stereo_seed_err_px < cfg.klt_single_level_seed_px:
                levels = 0  # the plane predicted the last keyframe's matches to a fraction of the window
            # one level: only the windows KLT reads need warping. The back check tracks into that mosaic too: a
            # track that comes back within max_fb_error_px reads only its own tile, one that does not is dropped
            # whatever it read (paper profile: the full warp for the back checks cost 1.3x the odometry)
            src, start = (
                _warped_windows(frame.left, H, pts, self._native_klt) if levels == 0 else _warped(frame.left, H, pts)
            )
            # the plane maps each feature onto the right image (the disparity line ignores the ground's roll)
            guess = _homography_map(H, pts)
            right_pts, ok = klt(src, frame.right, start, guess, levels, self._native_klt)
            if np.any(ok):
                self._stereo_seed_err_px = float(np.percentile(np.linalg.norm(right_pts[ok] - guess[ok], axis=1), 90))
        else:
            right_pts, ok = klt(frame.left, frame.right, pts, guess, levels, self._native_klt)
        d = pts[:, 0] - right_pts[:, 0] + self._doffs
        ok &= (np.abs(pts[:, 1] - right_pts[:, 1]) < cfg.max_epipolar_px) & (d > cfg.min_disparity_px)
        if cfg.stereo_back_check:  # only the matches that passed the row and disparity tests (the same result)
            back, ok_b = klt_where(frame.right, frame.left, right_pts, pts, levels, ok, self._native_klt)
            ok &= ok_b & (np.linalg.norm(back - pts, axis=1) < cfg.max_fb_error_px)
        n = int(np.count_nonzero(ok))
        ids = np.arange(self._next_track_id, self._next_track_id + n, dtype=np.int64)
        self._next_track_id += n
        uv_l, uv_r = pts[ok], right_pts[ok]
        X = triangulate(uv_l, uv_r, self._K, self._B, self._doffs)
        return _Tracks(ids, uv_l, uv_r, X, np.ones(n, np.int32), strength[ok], np.zeros(n, np.float32))

    def _rematch(self, frame: _Frame, tr: _Tracks, plane: tuple[FloatArray, float] | None) -> _Tracks:
        """Carried tracks stereo-matched again in their new keyframe: one KLT level, seeded at the tracked right
        pixel (the left pixel and the identity stay); the disparity is then measured directly, not as the
        difference of two temporal tracks."""
        cfg = self.config
        pts, guess = tr.uv_left, tr.uv_right
        if pts.shape[0] == 0:
            return tr
        if cfg.stereo_warp and plane is not None:
            H = stereo_homography(plane[0], plane[1], self._K, self._B, self._doffs)
            src, start = _warped_windows(frame.left, H, pts, self._native_klt)
            right_pts, ok = klt(src, frame.right, start, guess, 0, self._native_klt)
        else:
            right_pts, ok = klt(frame.left, frame.right, pts, guess, 0, self._native_klt)
        d = pts[:, 0] - right_pts[:, 0] + self._doffs
        ok &= (np.abs(pts[:, 1] - right_pts[:, 1]) < cfg.max_epipolar_px) & (d > cfg.min_disparity_px)
        ok &= np.linalg.norm(right_pts - guess, axis=1) < cfg.inlier_px
        out = _Tracks(*(a[ok] for a in _fields(tr)))
        return replace(
            out, uv_right=right_pts[ok], X=triangulate(pts[ok], right_pts[ok], self._K, self._B, self._doffs)
        )

    def _select_tracks(self, tr: _Tracks, nb_r: int, nb_c: int) -> tuple[_Tracks, npt.NDArray[np.bool_]]:
        """One carried track per image bucket (and one far one), and the (nb_r, nb_c) grid of buckets they hold.

        Within a bucket the preference is: fits well (last residual under half ``inlier_px``), then the strongest
        corner (contrast-normalised score at detection: measured better than the longest-lived first, 0.0119 ->
        0.0100 deg/m on the rover, 0.0016 -> 0.0013 on the car), then the longest-lived. A bucket whose winner is near
        also keeps its best far track (disparity under ``fx / far_depth_baselines``): rotation is measured best
        on far points, whose depth errors hardly move their pixels.
        """
        cfg = self.config
        b = cfg.bucket_px
        col = np.clip((tr.uv_left[:, 0] // b).astype(np.int64), 0, max(nb_c - 1, 0))
        row = np.clip((tr.uv_left[:, 1] // b).astype(np.int64), 0, max(nb_r - 1, 0))
        cell = row * nb_c + col
        good = tr.residual_px < 0.5 * cfg.inlier_px
        far = (tr.uv_left[:, 0] - tr.uv_right[:, 0] + self._doffs) < self._K[0, 0] / cfg.far_depth_baselines
        order = np.lexsort((-tr.age, -tr.strength, ~good, cell))
        _, first = np.unique(cell[order], return_index=True)
        win = order[first]
        pick = np.zeros(cell.size, bool)
        pick[win] = True
        near_cells = np.zeros(nb_r * nb_c, bool)
        near_cells[cell[win[~far[win]]]] = True
        cand = np.flatnonzero(far & ~pick & near_cells[cell])
        if cand.size:
            o = cand[np.lexsort((-tr.age[cand], -tr.strength[cand], ~good[cand], cell[cand]))]
            _, f = np.unique(cell[o], return_index=True)
            pick[o[f]] = True
        occupied = np.zeros(nb_r * nb_c, bool)
        occupied[cell[pick]] = True
        kept = _Tracks(*(a[pick] for a in _fields(tr)))
        return kept, occupied.reshape(nb_r, nb_c)

    def _plane_frac(self, tr: _Tracks, plane: tuple[FloatArray, float]) -> float:
        """Fraction of the tracks whose disparity the plane explains (within plane_tol_px + 5 %).

        The plane's disparity at a feature's pixel is ``d_meas * (n . X) / d`` (the ray through the pixel meets
        the plane at depth ``z d / (n . X)``), so the residual needs no reprojection.
        """
        n, d0 = plane
        disp = tr.uv_left[:, 0].astype(np.float64) - tr.uv_right[:, 0] + self._doffs
        pred = disp * (tr.X @ n) / d0
        on = np.abs(disp - pred) < self.config.plane_tol_px + 0.05 * np.abs(pred)
        return float(np.mean(on)) if on.size else 0.0

    def _weak(self, n_inliers: int) -> bool:
        ratio, history = self.config.weak_inlier_ratio, self._inlier_history
        return ratio > 0 and len(history) >= 3 and n_inliers < ratio * float(np.median(history))

    def _plausible(self, cur_from_key: FloatArray | None, step_guess: FloatArray, dt: float) -> bool:
        """The step's change of speed from the motion model's is within ``max_accel_mps2`` (no model: True)."""
        if cur_from_key is None or self.config.max_accel_mps2 <= 0 or self._velocity is None or dt <= 0:
            return True
        t_prev = (cur_from_key @ invert(self._prev_from_key))[:3, 3]
        speed_mps = float(np.linalg.norm(step_guess[:3, 3])) / dt
        bound_m = self.config.max_accel_mps2 * dt * dt + speed_mps * self.config.stamp_jitter_ms * 1e-3
        return float(np.linalg.norm(t_prev - step_guess[:3, 3])) <= bound_m

    def _search_again(
        self,
        key: _Frame,
        cur: _Frame,
        step_guess: FloatArray,
        dt: float,
        dt_key: float,
        first: tuple[FloatArray | None, int, int, float, str, _Tracks | None],
    ) -> tuple[FloatArray | None, int, int, float, str, _Tracks | None]:
        """The alternatives of a weak or implausible step: the plausible hypothesis with the most inliers, else the
        one with the most inliers (``weak_inlier_ratio``, ``max_accel_mps2``)."""
        found = [(first, self._last_information)]

        def rank(h: tuple[tuple[Any, ...], Any]) -> tuple[bool, int]:
            return self._plausible(h[0][0], step_guess, dt), int(h[0][2])

        def attempt(cur_from_key: FloatArray, seeded: bool = True) -> None:
            again = self._visual(key, cur, cur_from_key, dt_key, seeded=seeded)
            if again[0] is not None:
                found.append((again, self._last_information))

        attempt(self._with_rotation(step_guess, np.eye(3)) @ self._prev_from_key)  # the same displacement, no turn
        attempt(np.eye(4), seeded=False)  # no seed: the full pyramid
        if not rank(max(found, key=rank))[0]:
            # Every hypothesis breaks the acceleration bound: the displacement is aliased (a repeated pattern
            # along the motion, seeds a turn away: the motion model's rotation when there is no gyro). Sweep the
            # turn about the vehicle's up axis with the model's displacement, as a gyro would seed it
            up = self._rect_from_vehicle[:3, :3] @ np.array([0.0, 0.0, 1.0])
            for deg in self.config.turn_sweep_deg:
                R = cv2.Rodrigues(up * np.radians(deg))[0] @ step_guess[:3, :3]
                attempt(self._with_rotation(step_guess, R) @ self._prev_from_key)
        best, self._last_information = max(found, key=rank)  # the first of equals: the original
        return best

    @staticmethod
    def _with_rotation(step: FloatArray, R: FloatArray) -> FloatArray:
        """``step`` (cur_from_prev) turned by ``R`` instead, its displacement in the previous frame (c = -R^T t)
        kept."""
        out = step.copy()
        out[:3, 3] = R @ (step[:3, :3].T @ step[:3, 3])
        out[:3, :3] = R
        return out

    def _predict(self, dt: float) -> FloatArray:
        if self._velocity is None:
            return np.eye(4)
        T, dt0 = self._velocity
        return scale_motion(T, dt / dt0) if dt0 > 0 else T

    def _fallback(self, t_prev_ns: int, t_ns: int, dt: float) -> tuple[FloatArray, MotionSource]:
        ext = self.external_odometry
        if ext is not None:
            T, inside = ext.interpolate_with_mask(np.asarray([t_prev_ns, t_ns], np.int64), OutOfRange.NAN)
            if bool(np.all(inside)):
                prev_from_cur_vehicle = invert(T[0]) @ T[1]
                cur_from_prev = invert(self._rect_from_vehicle @ prev_from_cur_vehicle @ self._vehicle_from_rect)
                return cur_from_prev, MotionSource.EXTERNAL
        if self._velocity is not None:
            return self._predict(dt), MotionSource.CONSTANT_VELOCITY
        return np.eye(4), MotionSource.NONE

    def _visual(
        self, key: _Frame, cur: _Frame, guess: FloatArray, dt: float, seeded: bool = True
    ) -> tuple[FloatArray | None, int, int, float, str, _Tracks | None]:
        """Motion ``cur_from_key`` (None when the images fail), matches, inliers, RMS, the reason of a failure, and
        the keyframe's inlier tracks measured in ``cur`` (their points moved into ``cur``'s frame)."""
        cfg = self.config
        n = key.X.shape[0]
        if n < cfg.min_inliers:
            return (
                None,
                0,
                0,
                float("nan"),
                Failure(
                    FallbackReason.FEW_KEYFRAME_FEATURES, f"keyframe has {n} stereo features (< {cfg.min_inliers})"
                ),
                None,
            )
        pl, pr = project_stereo(apply(guess, key.X), self._K, self._B, self._doffs)
        seed_l: npt.NDArray[np.float32] = np.where(np.isfinite(pl), pl, key.uv_left).astype(np.float32)
        seed_r: npt.NDArray[np.float32] = np.where(np.isfinite(pr), pr, key.uv_right).astype(np.float32)
        predicted = seeded and self._velocity is not None
        levels = cfg.klt_seeded_levels if predicted else cfg.klt_levels
        if predicted and self._seed_err_px < cfg.klt_single_level_seed_px:
            levels = 0  # the last prediction was good to a fraction of the window: no pyramid needed
        src_l, src_r, start_l, start_r = key.left, key.right, key.uv_left, key.uv_right
        if cfg.ground_warp and predicted and key.plane is not None and key.plane_ok:
            # the ground patches deform between frames (perspective): track from the keyframe images warped by
            # the ground-plane homography of the predicted motion, so windows are compared undistorted
            Hl, Hr = ground_homographies(guess, key.plane[0], key.plane[1], self._K, self._B, self._doffs)
            # one level: only the windows KLT reads need warping (the back check as in stereo matching)
            if levels == 0:
                src_l, start_l = _warped_windows(key.left, Hl, key.uv_left, self._native_klt)
                src_r, start_r = _warped_windows(key.right, Hr, key.uv_right, self._native_klt)
            else:
                src_l, start_l = _warped(key.left, Hl, key.uv_left)
                src_r, start_r = _warped(key.right, Hr, key.uv_right)
        # each track only where the tests before it passed: a point's KLT result does not depend on the others
        # (features.klt_where), so this is the same result; a small saving (a failed track fails fast)
        uvl, ok_l = klt(src_l, cur.left, start_l, seed_l, levels, self._native_klt)
        uvr, ok = klt_where(src_r, cur.right, start_r, seed_r, levels, ok_l, self._native_klt)
        ok &= np.abs(uvl[:, 1] - uvr[:, 1]) < cfg.max_epipolar_px
        ok &= uvl[:, 0] - uvr[:, 0] + self._doffs > cfg.min_disparity_px
        if cfg.temporal_back_check:
            back, ok_b = klt_where(cur.left, src_l, uvl, start_l, levels, ok, self._native_klt)
            ok &= ok_b & (np.linalg.norm(back - start_l, axis=1) < cfg.max_fb_error_px)
        n_matches = int(np.count_nonzero(ok))
        if n_matches < cfg.min_inliers:
            return (
                None,
                n_matches,
                0,
                float("nan"),
                Failure(FallbackReason.FEW_TEMPORAL_MATCHES, f"{n_matches} temporal matches (< {cfg.min_inliers})"),
                None,
            )
        X = key.X[ok]
        ul = uvl[ok].astype(np.float64)
        ur = uvr[ok].astype(np.float64)
        T, inl = ransac_pnp(X, ul, self._K, guess, cfg.ransac_reproj_px, cfg.ransac_iterations, cfg.ransac_confidence)
        if T is None or np.count_nonzero(inl) < cfg.min_inliers:
            return (
                None,
                n_matches,
                int(np.count_nonzero(inl)),
                float("nan"),
                Failure(FallbackReason.NO_CONSENSUS, "RANSAC found no consensus"),
                None,
            )
        for _ in range(2):
            T = _refine_stereo(
                self._native_refine, T, X[inl], ul[inl], ur[inl], self._K, self._B, cfg.huber_px, doffs_px=self._doffs
            )
            r = stereo_residuals(T, X, ul, ur, self._K, self._B, self._doffs)
            err = np.max(np.abs(r), axis=1)
            inl = np.isfinite(err) & (err < cfg.inlier_px)
            if np.count_nonzero(inl) < cfg.min_inliers:
                break
        n_inl = int(np.count_nonzero(inl))
        if n_inl < cfg.min_inliers:
            return (
                None,
                n_matches,
                n_inl,
                float("nan"),
                Failure(FallbackReason.FEW_INLIERS, f"{n_inl} inliers after refinement (< {cfg.min_inliers})"),
                None,
            )
        X_key = X[inl]
        if cfg.two_view_ba:
            T, X_key = _two_view(
                self._native_refine,
                T,
                X[inl],
                key.uv_left[ok][inl].astype(np.float64),
                key.uv_right[ok][inl].astype(np.float64),
                ul[inl],
                ur[inl],
                self._K,
                self._B,
                cfg.huber_px,
                doffs_px=self._doffs,
            )
            r = stereo_residuals(T, X, ul, ur, self._K, self._B, self._doffs)
        rms = float(np.sqrt(np.mean(r[inl] ** 2)))
        if cfg.symmetric:
            # the same inliers the other way round: points triangulated now, reprojected into the keyframe
            kl = key.uv_left[ok][inl].astype(np.float64)
            kr = key.uv_right[ok][inl].astype(np.float64)
            Xc = triangulate(ul[inl], ur[inl], self._K, self._B, self._doffs)
            Tb = _refine_stereo(
                self._native_refine, invert(T), Xc, kl, kr, self._K, self._B, cfg.huber_px, doffs_px=self._doffs
            )
            T = average_motion(T, invert(Tb))
        self._last_flow_px = float(np.median(np.linalg.norm(ul[inl] - key.uv_left[ok][inl], axis=1)))
        if rms > cfg.max_rms_px:
            return (
                None,
                n_matches,
                n_inl,
                rms,
                Failure(FallbackReason.HIGH_RMS, f"reprojection RMS {rms:.2f} px (> {cfg.max_rms_px})"),
                None,
            )
        speed = float(np.linalg.norm(T[:3, 3])) / max(dt, 1e-9)
        turn = float(np.linalg.norm(cv2.Rodrigues(T[:3, :3])[0])) / max(dt, 1e-9)
        if speed > cfg.max_speed_mps or turn > cfg.max_turn_radps:
            return (
                None,
                n_matches,
                n_inl,
                rms,
                Failure(FallbackReason.IMPLAUSIBLE_MOTION, f"implausible motion ({speed:.1f} m/s, {turn:.2f} rad/s)"),
                None,
            )
        # how far off the prediction was, over all the keyframe's features (not only the tracks that survived,
        # which a poor prediction at one pyramid level would bias towards small errors)
        moved, _ = project_stereo(apply(T, key.X), self._K, self._B, self._doffs)
        miss = np.linalg.norm(moved - pl, axis=1)
        self._seed_err_px = float(np.percentile(miss[np.isfinite(miss)], 90)) if np.isfinite(miss).any() else np.inf
        self._last_information = motion_information(
            T, X[inl], ul[inl], ur[inl], self._K, self._B, cfg.huber_px, self._doffs
        )
        sel = np.flatnonzero(ok)[inl]
        kt = key.tracks
        tracks = _Tracks(
            kt.track_id[sel],
            uvl[sel],
            uvr[sel],
            apply(T, X_key),  # the points as the two-view adjustment refined them, in cur's frame
            kt.age[sel] + np.int32(1),
            kt.strength[sel],
            np.max(np.abs(r[inl]), axis=1).astype(np.float32),
        )
        return T, n_matches, n_inl, rms, "", tracks

    def health(self) -> dict[str, Any]:
        """Counts of steps per status and source, for reports."""
        out: dict[str, Any] = {"frames": len(self.steps)}
        for s in OdometryStatus:
            out[s.value] = sum(1 for st in self.steps if st.status is s)
        out["gaps"] = sum(1 for st in self.steps if st.gap)
        out["searched_again"] = sum(1 for st in self.steps if st.searched_again)
        return out


def _rotation4(R: FloatArray) -> FloatArray:
    """A (3, 3) rotation as a 4x4 motion."""
    out = np.eye(4)
    out[:3, :3] = R
    return out


def _angle_deg(a: FloatArray, b: FloatArray) -> float:
    """Rotation angle (deg) between the rotations of two 4x4 motions."""
    c = (float(np.trace(a[:3, :3].T @ b[:3, :3])) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def fit_ground_plane(X: FloatArray, trim: float = 3.0) -> tuple[FloatArray, float] | None:
    """The dominant plane ``n . X = d`` (unit n, d > 0 m: distance from the camera) of (N, 3) points.

    Least squares (SVD), refitted once without the points farther than ``trim`` median distances from the
    first fit (boxes, stones). None when there are too few points or the fit is degenerate.
    """
    if X.shape[0] < 10 or not np.all(np.isfinite(X)):
        return None
    keep = np.ones(X.shape[0], bool)
    n, d = np.zeros(3), 0.0
    for _ in range(2):
        c = X[keep].mean(axis=0)
        n = np.linalg.svd(X[keep] - c, full_matrices=False)[2][2]
        d = float(n @ c)
        r = np.abs(X @ n - d)
        keep = r <= trim * max(float(np.median(r)), 1e-6)
        if np.count_nonzero(keep) < 10:
            return None
    if d < 0:
        n, d = -n, -d
    return (n, d) if d > 1e-3 else None


def ground_homographies(
    cur_from_key: FloatArray, n: FloatArray, d: float, K: FloatArray, baseline_m: float, doffs_px: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """(3, 3) homographies keyframe -> current pixels of the plane ``n . X = d`` (keyframe left rectified frame),
    left and right image, for the rectified-left motion ``cur_from_key``: ``H = K (R + t n^T / d) K^-1``."""
    R, t = cur_from_key[:3, :3], cur_from_key[:3, 3]
    b = np.array([baseline_m, 0.0, 0.0])
    Kr = K.copy()
    Kr[0, 2] += doffs_px
    Hl = K @ (R + np.outer(t, n) / d) @ np.linalg.inv(K)
    # right camera: X_r = X - b, so the plane is n . X_r = d - n . b and the motion's translation R b + t - b
    Hr = Kr @ (R + np.outer(R @ b + t - b, n) / (d - float(n @ b))) @ np.linalg.inv(Kr)
    return Hl, Hr


def stereo_homography(n: FloatArray, d: float, K: FloatArray, baseline_m: float, doffs_px: float = 0.0) -> FloatArray:
    """(3, 3) homography left -> right rectified pixels of the plane ``n . X = d`` (left rectified frame)."""
    Kr = K.copy()
    Kr[0, 2] += doffs_px
    return np.asarray(Kr @ (np.eye(3) - np.outer([baseline_m, 0.0, 0.0], n) / d) @ np.linalg.inv(K))


def _homography_map(H: FloatArray, uv: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """(N, 2) float32 pixels mapped by the 3x3 homography H."""
    out = cv2.perspectiveTransform(uv.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    return np.asarray(out, dtype=np.float32)


def _two_view(
    use_native: bool,
    T0: FloatArray,
    X0: FloatArray,
    key_left: FloatArray,
    key_right: FloatArray,
    cur_left: FloatArray,
    cur_right: FloatArray,
    K: FloatArray,
    baseline_m: float,
    huber_px: float,
    doffs_px: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """:func:`~groundmap.odometry.motion.refine_two_view` (3 iterations), in the compiled core when ``use_native``:
    the same steps per point in one pass instead of ~60 numpy passes over (N,) arrays (paper profile, 5600
    inliers: ~12 CPU-ms a frame -> ~1; results equal to ~1e-15 of the pose, tests/test_odometry_native.py)."""
    if not use_native:
        return refine_two_view(
            T0, X0, key_left, key_right, cur_left, cur_right, K, baseline_m, huber_px, doffs_px=doffs_px
        )
    T, X = native.core().two_view_ba(
        np.ascontiguousarray(T0, dtype=np.float64),
        np.ascontiguousarray(X0, dtype=np.float64),
        np.ascontiguousarray(key_left, dtype=np.float64),
        np.ascontiguousarray(key_right, dtype=np.float64),
        np.ascontiguousarray(cur_left, dtype=np.float64),
        np.ascontiguousarray(cur_right, dtype=np.float64),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        float(baseline_m),
        float(huber_px),
        3,
        float(doffs_px),
    )
    return np.asarray(T, dtype=np.float64), np.asarray(X, dtype=np.float64)


def _refine_stereo(
    use_native: bool,
    T0: FloatArray,
    X: FloatArray,
    uv_left: FloatArray,
    uv_right: FloatArray,
    K: FloatArray,
    baseline_m: float,
    huber_px: float,
    doffs_px: float = 0.0,
) -> FloatArray:
    """:func:`~groundmap.odometry.motion.refine_stereo` (8 iterations at most), in the compiled core when
    ``use_native`` (one pass over the points per iteration; results equal to rounding)."""
    if not use_native:
        return refine_stereo(T0, X, uv_left, uv_right, K, baseline_m, huber_px, doffs_px=doffs_px)
    T = native.core().stereo_gauss_newton(
        np.ascontiguousarray(T0, dtype=np.float64),
        np.ascontiguousarray(X, dtype=np.float64),
        np.ascontiguousarray(uv_left, dtype=np.float64),
        np.ascontiguousarray(uv_right, dtype=np.float64),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        float(baseline_m),
        float(huber_px),
        8,
        float(doffs_px),
    )
    return np.asarray(T, dtype=np.float64)


def _warped_windows(
    pyr: Pyramid, H: FloatArray, uv: npt.NDArray[np.float32], use_native: bool = False
) -> tuple[Pyramid, npt.NDArray[np.float32]]:
    """What :func:`_warped` gives one-level KLT, warping only the pixels it reads: a mosaic of small tiles.

    KLT on one pyramid level reads the source image only in a ``window + 1`` square around each point (bilinear
    interpolation) plus one pixel for its Scharr derivatives. So instead of the whole warped image, each
    feature's ``window + 3`` tile of it (the same pixels, sampled as ``cv2.warpPerspective`` samples them: the
    same fixed-point bilinear remap) is laid out in a grid on an image of the source's size (KLT wants both images
    the same size), and the returned start points sit in their tiles at the same sub-pixel offset. At 1600x1200
    with 7300 features that is 730k pixels instead of 1.9M and a tenth of the per-pixel arithmetic (the tile
    coordinates are a per-tile base plus one shared grid). Falls back to :func:`_warped` when the tiles do not fit.
    """
    h, w = pyr.image.shape[:2]
    q = _homography_map(H, uv)
    n = q.shape[0]
    tile = pyr.window_px + 3
    per_row, rows = w // tile, -(-n // max(w // tile, 1))
    if n == 0 or per_row == 0 or rows * tile > h or not np.all(np.isfinite(q)):
        return _warped(pyr, H, uv)
    origin = np.floor(q).astype(np.float64) - (pyr.window_px // 2 + 1)  # warped-image pixel of each tile's corner
    # source pixel of warped pixel (ox + gx, oy + gy) is Hi applied to it: a per-tile base plus one shared grid,
    # laid out as (grid row, tile row, grid column * tile column) so the arithmetic runs along image-long rows
    Hi = np.linalg.inv(H)
    base = np.empty((rows * per_row, 3))
    base[:n] = origin @ Hi[:, :2].T + Hi[:, 2]
    base[n:] = base[0]  # unused slots: copies of the first tile
    g = np.arange(tile, dtype=np.float64)
    grid = Hi[:, 0, None, None] * g[None, None, :] + Hi[:, 1, None, None] * g[None, :, None]  # (3, tile, tile)
    if use_native:
        # the same float32 map arithmetic, and the fixed-point maps cv2.remap would derive from it (bit for bit:
        # tests/test_odometry_native.py), without numpy's (rows, tile, L) temporaries or remap's own conversion
        xy, frac = native.core().warp_window_maps(base.astype(np.float32), grid.astype(np.float32), rows, per_row)
        tiles = cv2.remap(pyr.image, xy, frac, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    else:
        b = np.repeat(base.astype(np.float32).reshape(rows, 1, per_row, 3), tile, axis=2)  # (rows, 1, L, 3)
        grid_l = np.tile(grid.astype(np.float32), (1, 1, per_row))  # (3, tile, L)
        den = b[..., 2] + grid_l[2]
        mx = ((b[..., 0] + grid_l[0]) / den).reshape(rows * tile, per_row * tile)
        my = ((b[..., 1] + grid_l[1]) / den).reshape(rows * tile, per_row * tile)
        tiles = cv2.remap(pyr.image, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mosaic = np.zeros(pyr.image.shape, pyr.image.dtype)  # calloc: the untouched rest stays unwritten pages
    mosaic[: rows * tile, : per_row * tile] = tiles
    k = np.arange(n)
    corner = np.stack([(k % per_row) * tile, (k // per_row) * tile], axis=1)
    start = (corner + (q - origin)).astype(np.float32)
    return Pyramid(mosaic, pyr.window_px, 0), start


def _warped(pyr: Pyramid, H: FloatArray, uv: npt.NDArray[np.float32]) -> tuple[Pyramid, npt.NDArray[np.float32]]:
    """The pyramid's image warped by H (3x3, source -> destination pixels) and (N, 2) pixels mapped by H."""
    h, w = pyr.image.shape[:2]
    if H[2, 0] == 0.0 and H[2, 1] == 0.0 and H[2, 2] == 1.0:
        # affine (the stereo homography of rectified cameras): warpAffine costs 2.5x less than warpPerspective
        img = cv2.warpAffine(pyr.image, H[:2], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    else:
        img = cv2.warpPerspective(pyr.image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    q = cv2.perspectiveTransform(uv.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2).astype(np.float32)
    return Pyramid(np.asarray(img, dtype=np.uint8), pyr.window_px, pyr.max_level), q
