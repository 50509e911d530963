"""The tracking loop: keyframe-based RGB-D visual odometry on any matcher.

For each new frame (every ``step``-th frame of the sequence):

1. features of the new image (``jaxglue.features.extract``; cached per frame in a
   :class:`FeatureStore`, so several matchers share one extraction),
2. the motion prior: the motion model predicts the new pose, and ``jaxglue.prior_from_depth``
   warps the keyframe's keypoints with the keyframe's depth under the predicted
   keyframe-to-new motion, and the new frame's keypoints back with its own depth (no prior in
   an IMU gap); with ``prior_covariance`` the prior also states the motion's covariance,
3. matching keyframe -> new frame with the chosen matcher,
4. the pose (:func:`jaxglue.track.pose.estimate_pose`): matches with depth in the keyframe
   (PnP) or in the new frame (projected back), hypotheses from RANSAC in each direction and
   the motion prediction, each refined by LM on its inliers; the most inliers wins, and a pose
   far from an IMU prediction is rejected (``gate_deg`` / ``gate_m``),
5. a new keyframe when the inliers fall below ``keyframe_min_inliers`` or the median image
   motion of the inliers exceeds ``keyframe_max_parallax_px``.

A frame is *lost* when PnP fails or keeps fewer than ``min_inliers`` inliers (a blank image, a
matcher that finds nothing): its pose is the motion model's prediction from the previous pose,
the record says why, and the frame becomes the keyframe when it has enough keypoints with depth
(re-initialisation), so tracking continues.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple

import cv2
import jax
import numpy as np

from jaxglue.data.common import DataError, Sequence
from jaxglue.features import SIFT_CONTRAST_THRESHOLD, FeatureConfig, Features, extract
from jaxglue.padding import bucket_size
from jaxglue.prior import Prior, gate_matches, pad_prior, prior_from_depth
from jaxglue.track.motion import ImuModel, keyframe_pose_covariance, make_motion
from jaxglue.track.pose import PoseConfig, estimate_pose
from jaxglue.uncertainty import pose_covariance
from jaxglue.track.trajectory import orthonormalized

MIN_DEPTH_M, MAX_DEPTH_M = 0.1, 10.0


_gate_compiled = jax.jit(gate_matches)


def gate_matches0(prior: Prior, matches0: np.ndarray, gate: float, pad_to: int | None = None) -> np.ndarray:
    """matches0 [N_A] (keyframe -> new frame, -1 = none) with the matches that `prior` rules out
    (:func:`jaxglue.prior.gate_matches`: squared Mahalanobis distance above `gate`) set to -1.

    Padded to `pad_to` rows (default: the keypoint buckets) and compiled once per shape: op by
    op it took ~6 ms per frame, compiled 0.3 ms."""
    m0 = np.asarray(matches0)
    nA, nB = len(prior.kpts_A), len(prior.kpts_B)
    NA, NB = (pad_to, pad_to) if pad_to else (bucket_size(nA), bucket_size(nB))
    padded = pad_prior(prior.numpy(), NA, NB)
    m0p = np.full(NA, -1, np.int32)
    m0p[:nA] = m0
    m1p = np.full(NB, -1, np.int32)
    i = np.flatnonzero(m0p >= 0)
    m1p[m0p[i]] = i
    batched = jax.tree.map(lambda x: x[None], padded)
    g0, _ = _gate_compiled(batched, m0p[None], m1p[None], np.float32(gate))
    return np.asarray(g0)[0, :nA].astype(m0.dtype)


def _gates(matcher: Callable, cfg: "TrackerConfig") -> bool:
    """Whether cfg.prior_gate applies to this matcher's matches (when a frame has a prior)."""
    return cfg.prior_gate > 0 and getattr(matcher, "gates_by_prior", False)


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Everything that decides a tracking run (written to the run folder's config.json)."""

    extractor: str = "sift"
    keypoints: int = 512
    nms_radius: float = 0.0            # px; 0 = the detector's raw top-N, as users pass them
    # SIFT's contrastThreshold (FeatureConfig.contrast_threshold): lower keeps the same top-N on
    # textured frames and fills blurred ones, where the default finds a fraction of N
    contrast_threshold: float = SIFT_CONTRAST_THRESHOLD
    # FeatureConfig.fill_contrast_threshold: frames with fewer than `keypoints` at
    # contrast_threshold are detected again at this lower one (0 = off)
    fill_contrast_threshold: float = 0.0
    motion: str = "imu"                # "imu" (GT increment + IMU-model error) | "constant-velocity"
    imu: ImuModel = ImuModel()
    step: int = 1                      # track every step-th frame
    min_inliers: int = 15              # fewer PnP inliers = lost
    ransac_px: float = 3.0
    ransac_iterations: int = 200
    refine: bool = True                # motion-only LM on the inliers
    # score the motion prediction as one more PnP hypothesis (refined on its own inliers): at
    # an inlier ratio of ~10 % RANSAC's random samples rarely find the pose; a VIO's prediction
    # often lies within a few px of it
    prediction_hypothesis: bool = True
    # also use matches whose depth is in the new frame only (their projection back into the
    # keyframe): RGB-D sensors leave holes, and not in the same pixels of both frames
    two_sided: bool = True
    # reject a pose further than this from the IMU prediction (motion "imu", outside gaps);
    # 0 turns the gate off
    gate_deg: float = 5.0
    gate_m: float = 0.15
    keyframe_min_inliers: int = 100
    keyframe_max_parallax_px: float = 40.0
    # state the motion model's covariance to the prior (per-keypoint widths, jaxglue.uncertainty);
    # for models trained with --prior-covariance. Only motion "imu" states one.
    prior_covariance: bool = False
    # error of the tracker's own keyframe -> previous-frame estimate (PnP), per axis, added to
    # the stated covariance when the previous frame is not the keyframe
    odometry_std_deg: float = 0.05
    odometry_std_m: float = 0.002
    # pad every frame's keypoints to the bucket of `keypoints` for the prior and the learned
    # matcher: one compiled shape, compiled before the first frame (TrackResult.warmup_s), so
    # no frame stalls for seconds when its keypoint count first reaches a smaller bucket (a
    # blurred frame), and every frame costs what a full one does (a budget, not a lucky median)
    fixed_shape: bool = True
    # the learned matcher's matches the prior rules out (squared Mahalanobis distance above
    # this, jaxglue.prior.gate_matches; with prior_covariance) are left out of the pose step;
    # when that leaves the frame lost, the pose step runs again on every match (the stated
    # covariance is not always honest: depth at edges, GT error, drift). 0 = off
    prior_gate: float = 0.0

    def __post_init__(self):
        if self.motion not in ("imu", "constant-velocity"):
            raise ValueError(f"TrackerConfig.motion: expected 'imu' or 'constant-velocity', got {self.motion!r}")
        for name, lo in (("keypoints", 1), ("step", 1), ("min_inliers", 4), ("ransac_iterations", 1),
                         ("keyframe_min_inliers", 4)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"TrackerConfig.{name}: expected an int >= {lo}, got {v!r}")
        for name in ("ransac_px", "keyframe_max_parallax_px", "nms_radius", "odometry_std_deg", "odometry_std_m",
                     "gate_deg", "gate_m", "prior_gate"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (name == "ransac_px" and v == 0):
                raise ValueError(f"TrackerConfig.{name}: expected a finite number >= 0 (> 0 for ransac_px), got {v!r}")
        self.features   # FeatureConfig checks its own fields (contrast_threshold: SIFT only, in (0, 1))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def pad_to(self) -> int | None:
        """Rows every frame's keypoints are padded to (None: their own bucket)."""
        return bucket_size(self.keypoints) if self.fixed_shape else None

    @property
    def pose(self) -> PoseConfig:
        return PoseConfig(ransac_px=float(self.ransac_px), ransac_iterations=self.ransac_iterations,
                          refine=self.refine, prediction_hypothesis=self.prediction_hypothesis,
                          two_sided=self.two_sided, gate_deg=self.gate_deg or math.inf,
                          gate_m=self.gate_m or math.inf)

    @property
    def features(self) -> FeatureConfig:
        return FeatureConfig(extractor=self.extractor, max_keypoints=self.keypoints, nms_radius=float(self.nms_radius),
                             contrast_threshold=self.contrast_threshold,
                             fill_contrast_threshold=self.fill_contrast_threshold)


class FeatureStore:
    """Features of each frame of one sequence, extracted once (with the time it took)."""

    def __init__(self, seq: Sequence, cfg: FeatureConfig):
        self.seq, self.cfg = seq, cfg
        self._feats: dict[int, tuple[Features, float]] = {}

    def get(self, k: int) -> tuple[Features, float]:
        """(features of frame k, extraction ms)."""
        if k not in self._feats:
            img = self.seq.image(k)
            t0 = time.perf_counter()
            f = extract(img, self.cfg)
            self._feats[k] = (f, 1e3 * (time.perf_counter() - t0))
        return self._feats[k]


class FrameRecord(NamedTuple):
    """What happened at one tracked frame (a row of the run folder's frames.csv)."""

    frame: int              # index in the sequence
    timestamp: float
    keyframe: int           # the keyframe it was matched against (-1 for the first frame)
    keypoints: int
    with_prior: bool
    matches: int
    inliers: int
    lost: bool
    new_keyframe: bool
    ms_features: float
    ms_prior: float
    ms_match: float
    ms_pnp: float
    note: str

    @property
    def ms_total(self) -> float:
        return self.ms_features + self.ms_prior + self.ms_match + self.ms_pnp


@dataclasses.dataclass
class TrackResult:
    """A tracked sequence: frames [F], times t [F] s, estimated poses [F, 4, 4], GT poses."""

    matcher: str
    frames: np.ndarray
    t: np.ndarray
    poses: np.ndarray
    gt: np.ndarray
    records: list[FrameRecord]
    # the tracked frame with the fewest inliers: {"frame", "keyframe", "kpts_kf", "kpts", "matches0",
    # "inlier0"} (matches0 / inlier0 over the keyframe's keypoints), for the picture of the run
    worst: dict | None = None
    warmup_s: float = 0.0   # compiling the prior and the matcher before the first frame

    @property
    def losses(self) -> int:
        return sum(r.lost for r in self.records)


class _Keyframe(NamedTuple):
    k: int
    pose: np.ndarray
    feats: Features
    xyz: np.ndarray      # [N, 3] back-projected keypoints in the keyframe camera (NaN: no depth)
    depth: np.ndarray    # [H, W] metres, for the prior's warp


def _backproject(feats: Features, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[N, 3] camera points of the keypoints at their nearest depth pixel (NaN without depth)."""
    H, W = depth.shape
    u = np.clip(np.rint(feats.kpts[:, 0]).astype(int), 0, W - 1)
    v = np.clip(np.rint(feats.kpts[:, 1]).astype(int), 0, H - 1)
    z = depth[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > MIN_DEPTH_M) & (z < MAX_DEPTH_M)
    x = (feats.kpts[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (feats.kpts[:, 1] - K[1, 2]) / K[1, 1] * z
    xyz = np.stack([x, y, z], 1)
    xyz[~ok] = np.nan
    return xyz


def _parallax(kf: _Keyframe, feats: Features, ia_inl: np.ndarray, m0: np.ndarray) -> float:
    """Median image motion (px) of the inlier matches between the keyframe and the new frame."""
    if len(ia_inl) == 0:
        return 0.0
    return float(np.median(np.linalg.norm(feats.kpts[m0[ia_inl]] - kf.feats.kpts[ia_inl], axis=1)))


def _warm_up(matcher: Callable, kf: _Keyframe, K: np.ndarray, size: tuple[int, int], cfg: TrackerConfig,
             with_gaps: bool) -> float:
    """Seconds spent compiling what every later frame calls (the prior builder and the matcher
    at the fixed shape ``cfg.pad_to``), by running them once on the first frame against itself.
    Nothing to do without a fixed shape (each bucket then compiles on first use)."""
    if cfg.pad_to is None or len(kf.feats.kpts) == 0:
        return 0.0
    t0 = time.perf_counter()
    prior, uses_prior = None, getattr(matcher, "uses_prior", True)
    if uses_prior:
        pose_cov = pose_covariance(0.1, 0.01) if cfg.prior_covariance and cfg.motion == "imu" else None
        prior = prior_from_depth(kf.feats.kpts, kf.feats.kpts, kf.depth, kf.depth, K, K, np.eye(4), size_A=size,
                                 size_B=size, depth_mode="nearest", pose_cov=pose_cov, pad_to=cfg.pad_to)
    if getattr(matcher, "takes_pad_to", False):
        geo = dict(pad_to=cfg.pad_to)
        if getattr(matcher, "takes_depth", False):
            z = np.nan_to_num(kf.xyz[:, 2], nan=0.0).astype(np.float32)
            geo.update(depth=(z, z), K=K)
        if uses_prior:
            matcher(kf.feats, kf.feats, prior, size, **geo)
        if with_gaps or not uses_prior:   # the calls without a motion prior
            matcher(kf.feats, kf.feats, None, size, **geo)
    if uses_prior and _gates(matcher, cfg):
        gate_matches0(prior, np.full(len(kf.feats.kpts), -1), cfg.prior_gate, cfg.pad_to)
    return time.perf_counter() - t0


def _depth_or_none(seq: Sequence, k: int) -> np.ndarray | None:
    if seq.frames[k].depth is None:
        return None
    try:
        return seq.depth(k)
    except DataError:
        return None


def track(seq: Sequence, matcher: Callable, cfg: TrackerConfig = TrackerConfig(), *,
          frames: range | None = None, store: FeatureStore | None = None,
          imu_gaps: set[int] | frozenset[int] = frozenset(), progress: bool = False,
          name: str | None = None) -> TrackResult:
    """Track `frames` of `seq` (default: all, every ``cfg.step``-th) with `matcher`.

    Args:
      seq: an RGB-D sequence with GT poses (``jaxglue.data`` readers); the first tracked frame
        starts at its GT pose, every later pose is estimated.
      matcher: a :mod:`jaxglue.track.matchers` matcher (``make_matcher(name, params)``).
      store: a :class:`FeatureStore` to share features between runs on the same sequence.
      imu_gaps: sequence frame indices whose motion prior is dropped (the matcher gets None;
        the PnP start is the constant-velocity prediction).
    Returns:
      :class:`TrackResult`.
    """
    frames = list(frames if frames is not None else range(0, len(seq), cfg.step))
    if len(frames) < 2:
        raise ValueError(f"frames: need at least 2 frames to track, got {len(frames)}")
    if any(not 0 <= k < len(seq) for k in frames):
        raise ValueError(f"frames: indices must lie in [0, {len(seq)}) for sequence {seq.name}")
    gt = [seq.frames[k].pose for k in frames]
    if any(p is None for p in gt):
        raise ValueError(f"sequence {seq.name}: every tracked frame needs a GT pose (for the start and the metrics)")
    store = store or FeatureStore(seq, cfg.features)
    if store.cfg != cfg.features:
        raise ValueError(f"store: features of {store.cfg}, but the tracker config asks for {cfg.features}")
    motion = make_motion(cfg.motion, seq, cfg.imu)
    fallback = make_motion("constant-velocity", seq)
    K = np.asarray(seq.K, np.float64)
    H, W = seq.image_size
    name = name or getattr(matcher, "name", type(matcher).__name__)

    f0, ms0 = store.get(frames[0])
    depth0 = _depth_or_none(seq, frames[0])
    if depth0 is None:
        raise ValueError(f"sequence {seq.name}: the first tracked frame ({frames[0]}) has no usable depth")
    kf = _Keyframe(frames[0], np.asarray(gt[0], np.float64), f0, _backproject(f0, depth0, K), depth0)
    poses, times = [kf.pose], [seq.frames[frames[0]].timestamp]
    records = [FrameRecord(frames[0], times[0], -1, len(f0.kpts), False, 0, 0, False, True, ms0, 0, 0, 0, "start at GT")]
    warmup_s = _warm_up(matcher, kf, K, (H, W), cfg, with_gaps=bool(imu_gaps))
    worst = None
    it = frames[1:]
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"track {seq.name} [{name}]", unit="frame", leave=False)
    for k_prev, k in zip(frames[:-1], it):
        t_new = seq.frames[k].timestamp
        feats, ms_feat = store.get(k)
        gap = k in imu_gaps
        model = fallback if gap else motion
        pred, cov_inc = model.predict_with_covariance(poses, times, t_new, k_prev, k)
        T_guess = np.linalg.inv(pred) @ kf.pose          # keyframe camera -> new camera
        pose_cov = None
        if cfg.prior_covariance and cov_inc is not None:
            pose_cov = keyframe_pose_covariance(np.linalg.inv(poses[-1]) @ pred, T_guess, cov_inc)
            if k_prev != kf.k:
                pose_cov = pose_cov + pose_covariance(cfg.odometry_std_deg, cfg.odometry_std_m)
        note, prior, ms_prior, ms_match, ms_pnp = "", None, 0.0, 0.0, 0.0
        # the new frame's depth serves the prior's B -> A warp, the pose step's reverse
        # matches and a new keyframe; loaded once, outside the timing, as a camera delivers
        # it with the image
        depth_new = _depth_or_none(seq, k) if len(feats.kpts) else None
        xyz_new = (_backproject(feats, depth_new, K) if depth_new is not None
                   else np.full((len(feats.kpts), 3), np.nan))
        m0 = np.full(len(kf.feats.kpts), -1, np.int64)
        if len(feats.kpts) == 0 or len(kf.feats.kpts) == 0:
            note = "no keypoints in the new frame"
        else:
            uses_prior = not gap and getattr(matcher, "uses_prior", True)   # a descriptor matcher skips the warp
            t0 = time.perf_counter()
            if uses_prior:   # both directions, as the model was trained
                prior = prior_from_depth(kf.feats.kpts, feats.kpts, kf.depth, depth_new, K, K, T_guess,
                                         size_A=(H, W), size_B=(H, W), depth_mode="nearest", pose_cov=pose_cov,
                                         pad_to=cfg.pad_to)
            t1 = time.perf_counter()
            geo = {}
            if getattr(matcher, "takes_depth", False):   # it fits a pose itself (two passes)
                geo = dict(depth=tuple(np.nan_to_num(x[:, 2], nan=0.0).astype(np.float32) for x in (kf.xyz, xyz_new)),
                           K=K)
            if getattr(matcher, "takes_pad_to", False):
                geo["pad_to"] = cfg.pad_to
            m0 = np.asarray(matcher(kf.feats, feats, prior, (H, W), **geo))
            t2 = time.perf_counter()
            ms_prior, ms_match = 1e3 * (t1 - t0), 1e3 * (t2 - t1)

        def solve(m0):
            """(usable keyframe rows, T, inlier positions in them, winning hypothesis, ms)."""
            matched = np.flatnonzero(m0 >= 0)
            has_depth = np.all(np.isfinite(kf.xyz[matched]), 1)
            if cfg.two_sided:
                has_depth |= np.all(np.isfinite(xyz_new[m0[matched]]), 1)
            ia = matched[has_depth]                      # keyframe keypoints of the usable matches
            if not len(ia):
                return ia, None, np.zeros(0, int), "", 0.0
            t0 = time.perf_counter()
            T, inl_mask, won = estimate_pose(kf.xyz[ia], xyz_new[m0[ia]], kf.feats.kpts[ia].astype(np.float64),
                                             feats.kpts[m0[ia]].astype(np.float64), K, T_guess, cfg.pose,
                                             gate=cfg.motion == "imu" and not gap)
            return ia, T, np.flatnonzero(inl_mask), won, 1e3 * (time.perf_counter() - t0)

        gated = prior is not None and _gates(matcher, cfg)
        t0 = time.perf_counter()
        m_all, m0 = m0, (gate_matches0(prior, m0, cfg.prior_gate, cfg.pad_to) if gated else m0)
        ms_gate = 1e3 * (time.perf_counter() - t0)
        ia, T, inl, won, ms_pnp = solve(m0)
        ms_pnp += ms_gate   # the pose stage's time includes the gate
        if gated and (T is None or len(inl) < cfg.min_inliers):
            ia2, T2, inl2, won2, ms2 = solve(m_all)
            ms_pnp += ms2
            if T2 is not None and len(inl2) > len(inl):
                m0, ia, T, inl, won = m_all, ia2, T2, inl2, won2
                note = f"the gated matches left the frame lost; the pose from every match ({len(inl)} inliers)"
        if won == "prediction":
            note = note or "pose from the motion prediction refined on its inliers (more than RANSAC's)"
        lost = T is None or len(inl) < cfg.min_inliers
        if lost:
            if T is None and won == "gated":
                note = note or (f"every pose hypothesis lay more than {cfg.gate_deg:g} deg / {cfg.gate_m:g} m "
                                f"from the IMU prediction")
            note = note or (f"PnP failed ({len(ia)} matches with depth)" if T is None
                            else f"{len(inl)} inliers < {cfg.min_inliers}")
            note += "; pose = motion prediction from the previous pose"
            pose = pred
        else:
            pose = kf.pose @ np.linalg.inv(T)
        pose = orthonormalized(pose[None])[0]   # keep long composition chains on SE(3)
        if worst is None or len(inl) < worst["n"]:
            inlier0 = np.zeros(len(m0), bool)
            inlier0[ia[inl]] = True
            worst = {"n": len(inl), "frame": k, "keyframe": kf.k, "kpts_kf": kf.feats.kpts, "kpts": feats.kpts,
                     "matches0": m0, "inlier0": inlier0}
        kf_used, new_kf = kf.k, False
        if lost or len(inl) < cfg.keyframe_min_inliers or _parallax(kf, feats, ia[inl], m0) > cfg.keyframe_max_parallax_px:
            if depth_new is not None and np.isfinite(xyz_new[:, 0]).sum() >= cfg.min_inliers:
                kf, new_kf = _Keyframe(k, pose, feats, xyz_new, depth_new), True
            if lost and not new_kf:
                note += "; keyframe kept (too few keypoints with depth)"
        poses.append(pose)
        times.append(t_new)
        records.append(FrameRecord(k, t_new, kf_used, len(feats.kpts), prior is not None, int((m0 >= 0).sum()), int(len(inl)), lost,
                                   new_kf, ms_feat, ms_prior, ms_match, ms_pnp, note))
    return TrackResult(name, np.asarray(frames), np.asarray(times), np.stack(poses), np.stack(gt), records, worst,
                       warmup_s)
