"""Matching without a motion estimate, in two passes: the model's own matches give the geometry.

A SLAM front end that lost its IMU, a relocalisation query or an offline pair has no motion
estimate. ``jaxglue.match(prior=None)`` then runs the cross steps without spatial information,
and the model is little better than its descriptors. Geometry does not depend on appearance,
so the classical remedy (guided matching, Hartley & Zisserman 11.8) carries over:

1. match without a prior (``jaxglue.match(..., prior=None)``);
2. fit the geometry to those matches with RANSAC:
   - keypoints and descriptors only: a fundamental matrix (OpenCV's MAGSAC++);
   - with depth at the keypoints and intrinsics (RGB-D, stereo, SLAM map points): the motion
     itself, by PnP (OpenCV's AP3P RANSAC, then Levenberg-Marquardt on the inliers);
3. match again with that geometry as the prior:
   - F: :func:`jaxglue.prior.prior_from_fundamental`, each keypoint's epipolar line in the
     other image as a band a few pixels wide;
   - a pose: :func:`jaxglue.prior.prior_from_keypoint_depth`, each keypoint's predicted
     position, with the width a small stated pose error gives it. A point is a stronger prior
     than a line.

When the first pass gives too few matches or RANSAC too few inliers, the first pass's result is
returned and :class:`TwoPassInfo` says why (with depth, PnP failing falls back to F first). The
second pass costs one more ``match`` call (the compiled code of a call with that kind of prior)
plus a few ms of RANSAC.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from jaxglue.api import MatchResult, _image_sizes, match
from jaxglue.baselines import mutual_nearest_neighbour
from jaxglue.model import MatcherParams
from jaxglue import checks
from jaxglue.prior import prior_from_fundamental, prior_from_keypoint_depth
from jaxglue.uncertainty import pose_covariance


@dataclasses.dataclass(frozen=True)
class TwoPassConfig:
    """How the geometry of the first pass becomes the prior of the second."""

    # first-pass matches above this confidence feed RANSAC (None: the call's threshold,
    # else the model's match_threshold)
    first_threshold: float | None = None
    ransac_px: float = 1.5          # RANSAC inlier threshold (px, distance to the epipolar line)
    ransac_confidence: float = 0.999
    ransac_iterations: int = 2000
    # fewer RANSAC candidates (first-pass matches, plus mutual NN) or inliers than this: the
    # first pass is the answer
    min_inliers: int = 15
    band_px: float = 2.0            # the epipolar band's standard deviation across the line (px)
    # times F's own uncertainty where each line lies (epipolar_line_std), added to band_px in
    # quadrature, so that a poorly constrained F does not hold the second pass to wrong lines.
    # Off by default: on the oracle (HoloLens, 80 pairs) factors 1-4 cost 1.0-3.6 F1 and moved
    # rotation accuracy by less than its pair-to-pair noise (docs/cross_scene.md)
    line_std_scale: float = 0.0
    # RANSAC also sees the descriptors' mutual nearest neighbours (unit descriptors), so the
    # geometry rests on more, and more widely spread, correct matches than the first pass's
    with_mutual_nn: bool = True
    # with depth: PnP inlier threshold (px), and the pose error per axis the second pass's prior
    # states (pose_cov): PnP on 100+ inliers is good to a few tenths of a degree
    pnp_px: float = 3.0
    pose_std_deg: float = 0.2
    pose_std_m: float = 0.005

    def __post_init__(self):
        def need(cond, field, what):
            if not cond:
                raise ValueError(f"TwoPassConfig.{field}: expected {what}, got {getattr(self, field)!r}")

        need(self.first_threshold is None or 0.0 <= self.first_threshold < 1.0, "first_threshold",
             "None or a value in [0, 1)")
        need(self.ransac_px > 0, "ransac_px", "a positive distance in pixels")
        need(0.0 < self.ransac_confidence < 1.0, "ransac_confidence", "a probability in (0, 1)")
        need(self.ransac_iterations >= 1, "ransac_iterations", "at least 1")
        need(self.min_inliers >= 8, "min_inliers", "at least 8 (a fundamental matrix needs 7-8 matches)")
        need(self.band_px > 0, "band_px", "a positive width in pixels")
        need(self.line_std_scale >= 0, "line_std_scale", "a factor >= 0")
        need(self.pnp_px > 0, "pnp_px", "a positive distance in pixels")
        need(self.pose_std_deg > 0, "pose_std_deg", "a positive angle in degrees")
        need(self.pose_std_m > 0, "pose_std_m", "a positive distance in metres")


class TwoPassInfo(NamedTuple):
    """What the two passes did.

    second_pass: whether the returned matches are the second pass's.
    geometry: "pose" (PnP with depth), "fundamental" or "" (no second pass).
    F_AB: [3, 3] the fundamental matrix (p_B^T F p_A = 0) that built the second pass's prior,
      None otherwise.
    T_AB: [4, 4] the PnP motion (X_B = R X_A + t) that built it, None otherwise.
    first_matches: the first pass's match count (above ``first_threshold``).
    inliers: RANSAC inliers among them (0 if RANSAC did not run).
    reason: why there was no second pass, or why PnP gave way to F ("" otherwise).
    first: the first pass's :class:`~jaxglue.api.MatchResult`.
    """

    second_pass: bool
    geometry: str
    F_AB: np.ndarray | None
    T_AB: np.ndarray | None
    first_matches: int
    inliers: int
    reason: str
    first: MatchResult


def fit_fundamental(pts_A: np.ndarray, pts_B: np.ndarray, config: TwoPassConfig = TwoPassConfig()
                    ) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC (MAGSAC++) fundamental matrix of matched pixels pts_A, pts_B [K, 2].

    Returns (F_AB [3, 3] or None, inlier mask [K] bool). Deterministic (OpenCV's USAC seeds its
    own generator)."""
    pts_A = np.ascontiguousarray(pts_A, np.float64).reshape(-1, 2)
    pts_B = np.ascontiguousarray(pts_B, np.float64).reshape(-1, 2)
    if len(pts_A) != len(pts_B):
        raise ValueError(f"pts_A, pts_B: expected equal counts, got {len(pts_A)} and {len(pts_B)}")
    none = (None, np.zeros(len(pts_A), bool))
    if len(pts_A) < 8:
        return none
    F, mask = cv2.findFundamentalMat(pts_A, pts_B, cv2.USAC_MAGSAC, config.ransac_px,
                                     config.ransac_confidence, config.ransac_iterations)
    if F is None or mask is None or F.shape != (3, 3) or not np.all(np.isfinite(F)):
        return none
    return F, mask.ravel().astype(bool)


def _hartley(pts: np.ndarray) -> np.ndarray:
    """[3, 3] similarity taking pixels pts [K, 2] to zero mean and RMS distance sqrt(2)."""
    c = pts.mean(0)
    s = np.sqrt(2.0) / max(float(np.sqrt(np.mean(np.sum((pts - c) ** 2, 1)))), 1e-9)
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def fundamental_covariance(F_AB: np.ndarray, pts_A: np.ndarray, pts_B: np.ndarray) -> np.ndarray | None:
    """First-order covariance [9, 9] of F_AB (row-major, at the scale given) from its inliers
    pts_A, pts_B [K, 2] pixels: the Gauss-Newton inverse of the Sampson errors' information on
    F's 7-dimensional manifold (unit norm, rank 2; Hartley & Zisserman 5.2 / 11.4), with the
    noise variance estimated from the residuals. In Hartley-normalised coordinates for
    conditioning, mapped back to pixels. None with fewer than 9 inliers or a degenerate set."""
    pts_A = np.asarray(pts_A, np.float64).reshape(-1, 2)
    pts_B = np.asarray(pts_B, np.float64).reshape(-1, 2)
    K = len(pts_A)
    if K < 9:
        return None
    TA, TB = _hartley(pts_A), _hartley(pts_B)
    x = np.concatenate([pts_A, np.ones((K, 1))], 1) @ TA.T
    y = np.concatenate([pts_B, np.ones((K, 1))], 1) @ TB.T
    Fn = np.linalg.inv(TB).T @ np.asarray(F_AB, np.float64) @ np.linalg.inv(TA)
    scale = np.linalg.norm(Fn)
    Fn = Fn / scale
    lB, lA = x @ Fn.T, y @ Fn                       # lines in B of x, in A of y
    den = np.sqrt(lB[:, 0] ** 2 + lB[:, 1] ** 2 + lA[:, 0] ** 2 + lA[:, 1] ** 2)
    g = (y[:, :, None] * x[:, None, :]).reshape(K, 9) / den[:, None]   # d(Sampson error)/d vec(Fn)
    e = g @ Fn.ravel()
    sigma2 = float(np.sum(e**2) / max(K - 7, 1))
    # tangent space: orthogonal to Fn (scale) and to d det/dFn = cofactor(Fn) (rank 2)
    null = np.stack([Fn.ravel(), _cofactor(Fn).ravel()], 1)
    u, _, _ = np.linalg.svd(null, full_matrices=True)
    U = u[:, 2:]                                     # [9, 7]
    H = U.T @ (g.T @ g) @ U
    if np.linalg.cond(H) > 1e12:
        return None
    cov_n = sigma2 * U @ np.linalg.inv(H) @ U.T
    # F_AB = scale * TB^T Fn TA: vec(F) = scale * kron(TB^T, TA^T) vec(Fn) (row-major vec)
    J = scale * np.kron(TB.T, TA.T)
    return J @ cov_n @ J.T


def _cofactor(M: np.ndarray) -> np.ndarray:
    """[3, 3] cofactor matrix of M (d det M / dM), defined for a singular (rank-2) F too."""
    return np.array([[M[(i + 1) % 3, (j + 1) % 3] * M[(i + 2) % 3, (j + 2) % 3]
                      - M[(i + 1) % 3, (j + 2) % 3] * M[(i + 2) % 3, (j + 1) % 3] for j in range(3)]
                     for i in range(3)])


def epipolar_line_std(F_AB: np.ndarray, cov_F: np.ndarray, kpts: np.ndarray, size_other) -> np.ndarray:
    """Standard deviation [N] (pixels) of where the epipolar line F_AB p of each keypoint p of
    kpts [N, 2] lies in the other image (size (H, W)), from F's covariance cov_F [9, 9]
    (:func:`fundamental_covariance`). The line's offset is uncertain by a different amount at
    each point along it; this is the largest over the feet of the image's corners and centre
    on the line, so the band covers the line's whole span in the image. For B's keypoints pass
    F_AB^T with the transposed covariance (:func:`transpose_covariance`)."""
    F = np.asarray(F_AB, np.float64)
    x = np.concatenate([np.asarray(kpts, np.float64).reshape(-1, 2), np.ones((len(kpts), 1))], 1)
    l = x @ F.T                                                     # [N, 3] lines in the other image
    n2 = np.maximum(l[:, 0] ** 2 + l[:, 1] ** 2, 1e-300)
    H, W = float(size_other[0]), float(size_other[1])
    probes = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1], [(W - 1) / 2, (H - 1) / 2]], np.float64)
    # foot of each probe on each line: q - (l . [q, 1]) n / |n|^2
    off = (probes @ l[:, :2].T + l[:, 2]).T                          # [N, 5]
    feet = probes[None] - (off / n2[:, None])[..., None] * l[:, None, :2]   # [N, 5, 2]
    p = np.concatenate([feet, np.ones(feet.shape[:2] + (1,))], -1)   # [N, 5, 3]
    gv = (p[:, :, :, None] * x[:, None, None, :]).reshape(len(x), 5, 9)   # d(l . p)/d vec(F)
    var = np.einsum("npi,ij,npj->np", gv, cov_F, gv) / n2[:, None]
    return np.sqrt(np.maximum(var.max(1), 0.0))


def transpose_covariance(cov_F: np.ndarray) -> np.ndarray:
    """The covariance [9, 9] of F^T given that of F (row-major vec)."""
    perm = np.arange(9).reshape(3, 3).T.ravel()
    return cov_F[np.ix_(perm, perm)]


def fit_pose(pts_A: np.ndarray, z_A: np.ndarray, pts_B: np.ndarray, K_A: np.ndarray, K_B: np.ndarray,
             config: TwoPassConfig = TwoPassConfig()) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC PnP motion T_AB [4, 4] (X_B = R X_A + t) from matched pixels pts_A, pts_B [K, 2]
    with A's z-depth z_A [K] (metres, 0 = unknown: not used): AP3P samples, then
    Levenberg-Marquardt on the inliers. Returns (T_AB or None, inlier mask [K] bool)."""
    pts_A = np.asarray(pts_A, np.float64).reshape(-1, 2)
    pts_B = np.asarray(pts_B, np.float64).reshape(-1, 2)
    z_A = np.asarray(z_A, np.float64).reshape(-1)
    inl = np.zeros(len(pts_A), bool)
    has = np.isfinite(z_A) & (z_A > 0)
    if has.sum() < 6:
        return None, inl
    K_A, K_B = np.asarray(K_A, np.float64), np.asarray(K_B, np.float64)
    idx = np.flatnonzero(has)
    # NumPy, not geometry.backproject: eager JAX compiles anew for every candidate count
    uv1 = np.concatenate([pts_A[idx], np.ones((len(idx), 1))], 1)
    X = (uv1 @ np.linalg.inv(K_A).T) * z_A[idx, None]
    img = np.ascontiguousarray(pts_B[idx])
    # OpenCV's RANSAC draws from cv::theRNG: seeded, so that a call gives the same answer twice
    cv2.setRNGSeed(0)
    ok, rvec, tvec, sel = cv2.solvePnPRansac(X, img, K_B, None, iterationsCount=200, reprojectionError=config.pnp_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    if not ok or sel is None or len(sel) < 6:
        return None, inl
    sel = sel.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[sel], img[sel], K_B, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, tvec.ravel()
    if not np.all(np.isfinite(T)):
        return None, inl
    # inliers of the refined motion
    Xb = X @ R.T + T[:3, 3]
    front = Xb[:, 2] > 1e-6
    proj = (Xb @ K_B.T)[:, :2] / np.where(front, Xb[:, 2], 1.0)[:, None]
    inl[idx] = front & (np.linalg.norm(proj - img, axis=1) < config.pnp_px)
    return T, inl


def match_two_pass(params: MatcherParams, kpts: Sequence[np.ndarray], desc: Sequence[np.ndarray], *,
                   image_size, scores: Sequence[np.ndarray] | None = None, threshold: float | None = None,
                   depth: Sequence[np.ndarray | None] | None = None, K: Sequence[np.ndarray] | None = None,
                   config: TwoPassConfig = TwoPassConfig(),
                   pad_to: int | None = None) -> tuple[MatchResult, TwoPassInfo]:
    """Match two images without a motion estimate: a first pass with ``prior=None``, then a
    second with the prior of the geometry RANSAC fits to the first's matches.

    Args: as :func:`jaxglue.match` (``prior`` is what this function makes), and
      depth: optional (z_A [N_A], z_B [N_B] or None) z-depth at the keypoints in metres,
        0 = unknown (RGB-D: ``jaxglue.geometry.sample_depth``; stereo; SLAM map points), with
      K: (K_A, K_B) [3, 3] intrinsics. Both given: the geometry is the motion, by PnP, and the
        second pass gets a point prior (falls back to F when PnP fails). Neither: a
        fundamental matrix and its epipolar prior.
      config: RANSAC and prior widths (:class:`TwoPassConfig`).
      pad_to: as in :func:`jaxglue.match`, for both passes and the second pass's prior.

    The model must use a prior (``params.config.uses_prior``): a model without one would match
    the same way twice.

    Returns:
      (result, info): the second pass's :class:`~jaxglue.api.MatchResult` (or the first's,
      when ``info.second_pass`` is False) and a :class:`TwoPassInfo`.
    """
    if not isinstance(params, MatcherParams):
        raise TypeError(f"params: expected MatcherParams (jaxglue.load / jaxglue.init), got {type(params).__name__}")
    if not params.config.uses_prior:
        raise ValueError("params: this model has no prior (attention='none'); a second pass would repeat the "
                         "first, use jaxglue.match")
    if (depth is None) != (K is None):
        raise ValueError("depth, K: give both (keypoint depths and intrinsics, for a PnP pose) or neither "
                         "(a fundamental matrix)")
    kA, kB = (np.asarray(k, np.float32) for k in kpts)
    if depth is not None:
        z_A, z_B, K_A, K_B = _check_depth(depth, K, len(kA), len(kB))
    t_call = params.config.match_threshold if threshold is None else float(threshold)
    t_first = t_call if config.first_threshold is None else config.first_threshold
    # one first pass serves both thresholds: RANSAC's matches and, if it is the answer, the call's
    low = match(params, kpts, desc, None, image_size=image_size, scores=scores, threshold=min(t_first, t_call),
                pad_to=pad_to)
    first = _at_threshold(low, t_call)
    idx = np.flatnonzero((low.matches0 >= 0) & (low.matching_scores0 > t_first))
    n_first = len(idx)
    pairs_A, pairs_B = idx, low.matches0[idx]
    if config.with_mutual_nn:
        # on unit descriptors, as the evaluation's mutual-NN baseline (raw SIFT norms vary ~2x).
        # NumPy, not model.unit_descriptors: eager JAX compiles anew for every keypoint count
        unit = [_unit_rows(d) for d in desc]
        nn = mutual_nearest_neighbour(unit[0], unit[1])
        extra = np.flatnonzero((nn >= 0) & ((low.matches0 < 0) | (low.matching_scores0 <= t_first)))
        pairs_A, pairs_B = np.concatenate([pairs_A, extra]), np.concatenate([pairs_B, nn[extra]])
    # the candidates (first-pass matches and mutual NN) decide whether RANSAC runs: where the
    # first pass sends nearly everything to the dustbin, mutual NN can still carry the geometry
    if len(pairs_A) < config.min_inliers:
        what = "first-pass matches" + (" and mutual NN" if config.with_mutual_nn else "")
        return first, TwoPassInfo(False, "", None, None, n_first, 0, f"{len(pairs_A)} {what} < "
                                  f"min_inliers={config.min_inliers}", first)
    size_A, size_B = _image_sizes(image_size)
    cand_A, cand_B = kA[pairs_A], kB[pairs_B]   # RANSAC's candidate correspondences [K, 2]
    why_not_pose = ""
    if depth is not None:
        T, inl = fit_pose(cand_A, z_A[pairs_A], cand_B, K_A, K_B, config)
        n_inl = int(inl.sum())
        if T is not None and n_inl >= config.min_inliers:
            prior = prior_from_keypoint_depth(kA, z_A, kB, z_B, K_A, K_B, T.astype(np.float32), size_A, size_B,
                                              pose_cov=pose_covariance(config.pose_std_deg, config.pose_std_m),
                                              pad_to=pad_to)
            second = match(params, kpts, desc, prior, image_size=image_size, scores=scores, threshold=threshold,
                           pad_to=pad_to)
            return second, TwoPassInfo(True, "pose", None, T, n_first, n_inl, "", first)
        why_not_pose = ("PnP found no pose" if T is None else
                        f"{n_inl} PnP inliers < min_inliers={config.min_inliers}") + "; "
    F, inl = fit_fundamental(cand_A, cand_B, config)
    n_inl = int(inl.sum())
    if F is None or n_inl < config.min_inliers:
        why = "RANSAC found no fundamental matrix" if F is None else \
            f"{n_inl} RANSAC inliers < min_inliers={config.min_inliers}"
        return first, TwoPassInfo(False, "", None, None, n_first, n_inl, why_not_pose + why, first)
    line_std = None
    if config.line_std_scale > 0:
        cov = fundamental_covariance(F, cand_A[inl], cand_B[inl])
        if cov is None:  # too few or degenerate inliers: no second pass on a geometry that weak
            return first, TwoPassInfo(False, "", None, None, n_first, n_inl, why_not_pose +
                                      "the fundamental matrix's inliers do not constrain it", first)
        line_std = (config.line_std_scale * epipolar_line_std(F, cov, kA, size_B),
                    config.line_std_scale * epipolar_line_std(F.T, transpose_covariance(cov), kB, size_A))
    prior = prior_from_fundamental(kA, kB, F, size_A, size_B, config.band_px, line_std_px=line_std, pad_to=pad_to)
    second = match(params, kpts, desc, prior, image_size=image_size, scores=scores, threshold=threshold,
                   pad_to=pad_to)
    return second, TwoPassInfo(True, "fundamental", F, None, n_first, n_inl, why_not_pose.rstrip("; "), first)


def _unit_rows(d) -> np.ndarray:
    """[N, C] descriptors (float32) divided by their L2 norm (zero rows stay zero)."""
    d = np.asarray(d, np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _at_threshold(r: MatchResult, t: float) -> MatchResult:
    """`r` (matched at a threshold <= t) with only the mutual matches whose probability exceeds
    t, as ``match(..., threshold=t)`` returns them (scores are before the threshold in both)."""
    m0 = np.where(r.matching_scores0 > t, r.matches0, -1).astype(np.int32)
    m1 = np.where(r.matching_scores1 > t, r.matches1, -1).astype(np.int32)
    i = np.flatnonzero(m0 >= 0)
    return r._replace(matches0=m0, matches1=m1, matches=np.stack([i, m0[i]], 1).astype(np.int32),
                      scores=r.matching_scores0[i])


def _check_depth(depth, K, nA: int, nB: int):
    """(z_A [N_A], z_B [N_B] or None, K_A, K_B) as float32, checked."""
    if not isinstance(depth, (tuple, list)) or len(depth) != 2:
        raise ValueError("depth: expected (z_A [N_A], z_B [N_B] or None)")
    if not isinstance(K, (tuple, list)) or len(K) != 2:
        raise ValueError("K: expected (K_A, K_B), each [3, 3]")
    out = []
    for name, z, n in (("depth[0]", depth[0], nA), ("depth[1]", depth[1], nB)):
        if z is None:
            if name == "depth[0]":
                raise ValueError("depth[0]: A's keypoint depths are needed for PnP (None only for B)")
            out.append(None)
            continue
        z = np.asarray(z, np.float32)
        checks.check_shape(name, z, (n,))
        checks.check_finite(name, z)
        if np.any(z < 0):
            raise ValueError(f"{name}: expected depths >= 0 (0 = unknown), got {int((z < 0).sum())} negative")
        out.append(z)
    Ks = []
    for name, k in (("K[0]", K[0]), ("K[1]", K[1])):
        checks.check_intrinsics(name, k)
        Ks.append(np.asarray(k, np.float32))
    return out[0], out[1], Ks[0], Ks[1]
