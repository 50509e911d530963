"""Geometry estimated from matches (OpenCV RANSAC) and its error against ground truth.

Relative pose: ``findEssentialMat`` on keypoints normalised by K (RANSAC, prob 0.99999,
threshold 1 px divided by the mean focal length, as SuperGlue and glue-factory do), then
``recoverPose`` on every E candidate, keeping the one with the most chirality inliers.
``recoverPose`` is called with keyword arguments only: OpenCV's Python binding has four
overloads, and a positional call such as ``recoverPose(E, p0, p1, K, distanceThresh,
mask=...)`` silently binds another one than intended (OpenCV 5.1 takes it as the
``(E, points1, points2, cameraMatrix[, R[, t[, mask]]])`` form, the threshold ignored).

Errors: rotation angle of R_est^T R_gt; translation-direction angle (E fixes t only up to
sign, so min(e, 180 - e)); pose error = max of the two. AUC of the error-recall curve
(trapezoid, curve starting at (0, 0) and ending at the threshold), failures count as inf.

Estimators (``method``): "ransac" is SuperGlue's protocol (OpenCV's plain RANSAC: the returned E
comes from the best 5-point sample, never refitted on its inliers), the default so that numbers
compare with published ones; "usac_accurate" is OpenCV's USAC framework (GC-RANSAC with local
optimisation on the inliers), 5-8x faster and more accurate on the real test pairs, so rankings
of matchers by rotation AUC can change with the estimator (see docs/results.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np

from jaxglue.geometry import corner_error

MIN_POSE_MATCHES = 5
MIN_HOMOGRAPHY_MATCHES = 4
# method names of estimate_relative_pose -> OpenCV flag
POSE_ESTIMATORS = {"ransac": cv2.RANSAC, "usac_accurate": cv2.USAC_ACCURATE}


class PoseEstimate(NamedTuple):
    """R [3, 3], t [3] (unit direction) mapping camera-0 points into camera 1; inliers [K] bool
    (RANSAC inliers of the essential matrix)."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray


def _check_matched_points(pts0, pts1, name="pts") -> tuple[np.ndarray, np.ndarray]:
    p0, p1 = np.asarray(pts0, np.float64), np.asarray(pts1, np.float64)
    if p0.ndim != 2 or p0.shape[1:] != (2,) or p0.shape != p1.shape:
        raise ValueError(f"{name}0/{name}1: expected two [K, 2] arrays of matched pixels, "
                         f"got {p0.shape} and {p1.shape}")
    if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(p1))):
        raise ValueError(f"{name}0/{name}1: matched points contain NaN or inf")
    return p0, p1


def _sample_order(n: int, seed: int | Sequence[int] | None) -> np.ndarray:
    """The order [n] the matches are handed to RANSAC in. OpenCV's RANSAC and USAC draw their
    minimal samples from a fixed internal random state (``cv2.setRNGSeed`` does not reach it),
    so their result depends only on the points and their order: seed None keeps the given
    order; an int (or a sequence of ints, as np.random.default_rng takes) shuffles it with that
    seed, which draws other samples (one RANSAC "repeat")."""
    if seed is None:
        return np.arange(n)
    return np.random.default_rng(seed).permutation(n)


def estimate_relative_pose(pts0, pts1, K0, K1, thresh_px: float = 1.0, conf: float = 0.99999,
                           seed: int | Sequence[int] | None = None, method: str = "ransac") -> PoseEstimate | None:
    """Relative pose from matched pixels pts0, pts1 [K, 2] of cameras K0, K1 [3, 3].

    Returns None when there are fewer than 5 matches or RANSAC finds no model (a failure).
    `method`: a key of POSE_ESTIMATORS ("ransac" = SuperGlue's protocol, "usac_accurate" =
    GC-RANSAC + local optimisation). `seed`: see :func:`_sample_order`; None (the default) keeps
    the given order, so the result is a deterministic function of the points.
    """
    if method not in POSE_ESTIMATORS:
        raise ValueError(f"method: expected one of {sorted(POSE_ESTIMATORS)}, got {method!r}")
    p0, p1 = _check_matched_points(pts0, pts1)
    if len(p0) < MIN_POSE_MATCHES:
        return None
    K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
    n0 = (p0 - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
    n1 = (p1 - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
    thresh = thresh_px / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    order = _sample_order(len(p0), seed)
    n0, n1 = n0[order], n1[order]
    try:  # OpenCV asserts on some degenerate samples (e.g. all points identical): a failure
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=POSE_ESTIMATORS[method], prob=conf,
                                       threshold=thresh)
    except cv2.error:
        return None
    if E is None or mask is None:
        return None
    best = None
    for k in range(len(E) // 3):
        Ek = E[3 * k:3 * k + 3]
        try:
            n, R, t, m = cv2.recoverPose(E=Ek, points1=n0, points2=n1, cameraMatrix=np.eye(3), mask=mask.copy())
        except cv2.error:
            continue
        if best is None or n > best[0]:
            best = (n, R, t.ravel())
    if best is None or best[0] == 0:
        return None
    # inliers: RANSAC's epipolar inliers (the chirality check of recoverPose rejects most points
    # at a near-zero baseline, where they triangulate at infinity, although they fit E)
    inliers = np.empty(len(order), bool)
    inliers[order] = mask.ravel() > 0  # back in the caller's order
    return PoseEstimate(best[1], best[2] / max(np.linalg.norm(best[2]), 1e-12), inliers)


def rotation_error_deg(R_est, R_gt) -> float:
    """Angle (degrees) of R_est^T R_gt."""
    c = (np.trace(np.asarray(R_est).T @ np.asarray(R_gt)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error_deg(t_est, t_gt, min_norm: float = 1e-9) -> float:
    """Angle (degrees) between translation directions, sign-invariant; 0 when |t_gt| is ~0
    (no direction to compare: the pose error is then the rotation error)."""
    a, b = np.asarray(t_est, np.float64).ravel(), np.asarray(t_gt, np.float64).ravel()
    nb = np.linalg.norm(b)
    if nb < min_norm:
        return 0.0
    c = np.dot(a, b) / max(np.linalg.norm(a) * nb, 1e-300)
    e = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return min(e, 180.0 - e)


def relative_pose_error(est: PoseEstimate | None, T_gt) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees; (inf, inf) for a failure."""
    if est is None:
        return float("inf"), float("inf")
    T = np.asarray(T_gt, np.float64)
    return rotation_error_deg(est.R, T[:3, :3]), translation_error_deg(est.t, T[:3, 3])


def pose_auc(errors, thresholds=(5.0, 10.0, 20.0)) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1].

    errors: [P] per-pair errors (inf = failure). The curve is the fraction of pairs with error
    <= e, from (0, 0), integrated by trapezoids up to the threshold and divided by it.
    """
    e = np.sort(np.asarray(errors, np.float64).ravel())
    if len(e) == 0:
        return [0.0 for _ in thresholds]
    if np.any(np.isnan(e)):
        raise ValueError("errors: NaN in the error list (use inf for failed pairs)")
    recall = np.arange(1, len(e) + 1) / len(e)
    e, recall = np.r_[0.0, e], np.r_[0.0, recall]
    out = []
    for t in thresholds:
        k = int(np.searchsorted(e, t, side="right"))  # points with error <= t
        x = np.r_[e[:k], t]
        y = np.r_[recall[:k], recall[k - 1]]
        out.append(float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / t))
    return out


def repeated_pose_auc(errors, thresholds=(5.0, 10.0, 20.0)) -> list[float]:
    """:func:`pose_auc` of errors [P] or [P, R] (R repeats of the estimate per pair, e.g. new
    prior draws and RANSAC sample orders): the mean over the R columns of each column's AUC."""
    e = np.asarray(errors, np.float64)
    e = e[:, None] if e.ndim == 1 else e
    if e.ndim != 2 or e.shape[1] == 0:
        raise ValueError(f"errors: expected [P] or [P, R] per-pair errors, got shape {e.shape}")
    return [float(x) for x in np.mean([pose_auc(e[:, r], thresholds) for r in range(e.shape[1])], axis=0)]


def paired_auc_difference(errors_a, errors_b, threshold: float = 5.0, draws: int = 1000,
                          seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """AUC@threshold of errors_a minus that of errors_b, with a paired-bootstrap interval.

    errors_a, errors_b: [P] per-pair errors (degrees, inf = failure) of two methods on the
    same P pairs, or [P, R] with R repeats per pair (the AUC is then :func:`repeated_pose_auc`,
    and a resampled pair brings all its repeats along). The pairs are resampled with
    replacement `draws` times (the same pairs for both methods, so their shared difficulty
    cancels). Returns (difference, low, high) as fractions of 1, the interval covering `level`
    of the resampled differences.
    """
    a = np.asarray(errors_a, np.float64)
    b = np.asarray(errors_b, np.float64)
    if a.shape != b.shape or a.ndim not in (1, 2) or a.size == 0:
        raise ValueError(f"errors_a/errors_b: expected two non-empty [P] or [P, R] arrays of one shape (the same "
                         f"pairs), got {a.shape} and {b.shape}")
    if not (isinstance(draws, int) and draws > 0 and 0 < level < 1):
        raise ValueError(f"draws/level: expected draws > 0 and level in (0, 1), got {draws!r}, {level!r}")

    def auc(x):
        return repeated_pose_auc(x, (threshold,))[0]

    idx = np.random.default_rng(seed).integers(0, len(a), (draws, len(a)))
    d = np.array([auc(a[k]) - auc(b[k]) for k in idx])
    lo, hi = np.quantile(d, [(1 - level) / 2, (1 + level) / 2])
    return auc(a) - auc(b), float(lo), float(hi)


def estimate_homography(pts0, pts1, thresh_px: float = 3.0,
                        seed: int | Sequence[int] | None = None) -> np.ndarray | None:
    """H [3, 3] with pts1 ~ H pts0 by RANSAC, or None (fewer than 4 matches / no model).
    `seed`: see :func:`_sample_order`."""
    p0, p1 = _check_matched_points(pts0, pts1)
    if len(p0) < MIN_HOMOGRAPHY_MATCHES:
        return None
    order = _sample_order(len(p0), seed)
    try:
        H, _ = cv2.findHomography(p0[order], p1[order], cv2.RANSAC, thresh_px)
    except cv2.error:
        return None
    if H is None or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return None
    return H / H[2, 2]


def homography_error(H_est: np.ndarray | None, H_gt, size0: tuple[int, int]) -> float:
    """Mean corner error (px) of image 0's corners; inf for a failure."""
    if H_est is None:
        return float("inf")
    return corner_error(H_est, np.asarray(H_gt, np.float64), size0)
