"""Descriptor-matching baselines on the same keypoints as the matcher.

* :func:`mutual_nearest_neighbour` - mutual NN in L2 descriptor distance.
* :func:`flann_ratio_match` - OpenCV FLANN (KD-tree) 2-NN with Lowe's ratio test.
* :func:`guided_match` - what SLAM front ends do when they track with a motion model
  (ORB-SLAM's SearchByProjection): for each keypoint of A with a predicted position in B,
  the nearest descriptor among B's keypoints within ``radius_px`` of the prediction, kept
  when it passes the ratio test against the second nearest in the window (a single candidate
  passes); a keypoint of B claimed twice keeps the closer descriptor.

All return matches0 [N_A] (index into B or -1).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["mutual_nearest_neighbour", "flann_ratio_match", "guided_match", "descriptor_distances"]


def mutual_nearest_neighbour(desc0: np.ndarray, desc1: np.ndarray, mask0=None, mask1=None) -> np.ndarray:
    """Mutual nearest neighbours in L2 descriptor distance: matches0 [N] (-1 = none)."""
    d0, d1 = np.asarray(desc0, np.float32), np.asarray(desc1, np.float32)
    n, m = len(d0), len(d1)
    if n == 0 or m == 0:
        return np.full(n, -1, np.int64)
    dist = np.sum(d0**2, 1)[:, None] + np.sum(d1**2, 1)[None] - 2 * d0 @ d1.T
    if mask0 is not None:
        dist[~np.asarray(mask0, bool)] = np.inf
    if mask1 is not None:
        dist[:, ~np.asarray(mask1, bool)] = np.inf
    j = np.argmin(dist, 1)
    i = np.argmin(dist, 0)
    ok = (i[j] == np.arange(n)) & np.isfinite(dist[np.arange(n), j])
    return np.where(ok, j, -1)


def descriptor_distances(desc0: np.ndarray, desc1: np.ndarray) -> np.ndarray:
    """L2 distances [N_A, N_B] between descriptor sets [N_A, C], [N_B, C]."""
    d0, d1 = np.asarray(desc0, np.float32), np.asarray(desc1, np.float32)
    sq = np.sum(d0**2, 1)[:, None] + np.sum(d1**2, 1)[None] - 2 * d0 @ d1.T
    return np.sqrt(np.maximum(sq, 0.0))


def flann_ratio_match(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.7, trees: int = 5,
                      checks: int = 50, seed: int = 0) -> np.ndarray:
    """FLANN KD-tree 2-NN matches A -> B passing dist_1 < ratio * dist_2 (not one-to-one,
    as in Lowe's test)."""
    d0, d1 = np.ascontiguousarray(desc0, np.float32), np.ascontiguousarray(desc1, np.float32)
    out = np.full(len(d0), -1, np.int64)
    if len(d0) == 0 or len(d1) < 2:
        return out
    cv2.setRNGSeed(int(seed))  # the randomised KD-trees are seeded for reproducible numbers
    matcher = cv2.FlannBasedMatcher(dict(algorithm=1, trees=trees), dict(checks=checks))
    for pair in matcher.knnMatch(d0, d1, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            out[pair[0].queryIdx] = pair[0].trainIdx
    return out


def guided_match(desc0: np.ndarray, desc1: np.ndarray, kpts1: np.ndarray, pred0: np.ndarray,
                 pred_valid0: np.ndarray, radius_px: float, ratio: float = 0.9) -> np.ndarray:
    """Nearest descriptor within `radius_px` of each predicted position (see module docstring).

    desc0 [N_A, C], desc1 [N_B, C]; kpts1 [N_B, 2] pixels; pred0 [N_A, 2] A's keypoints
    predicted in B (pixels) with pred_valid0 [N_A] bool.
    """
    n = len(desc0)
    out = np.full(n, -1, np.int64)
    if n == 0 or len(desc1) == 0:
        return out
    pred = np.asarray(pred0, np.float64)
    ok = np.asarray(pred_valid0, bool) & np.all(np.isfinite(pred), 1)
    diff = np.where(ok[:, None, None], pred[:, None, :], 0.0) - np.asarray(kpts1, np.float64)[None]
    inside = ok[:, None] & (np.sum(diff**2, -1) <= radius_px**2)
    dist = np.where(inside, descriptor_distances(desc0, desc1), np.inf)
    order = np.argsort(dist, 1)[:, :2]
    best = np.take_along_axis(dist, order[:, :1], 1)[:, 0]
    second = np.take_along_axis(dist, order[:, 1:2], 1)[:, 0] if dist.shape[1] > 1 else np.full(n, np.inf)
    keep = np.isfinite(best) & (~np.isfinite(second) | (best < ratio * second))
    cand = np.where(keep, order[:, 0], -1)
    # one-to-one: a keypoint of B claimed by several of A goes to the closest descriptor
    for j in np.unique(cand[cand >= 0]):
        rows = np.nonzero(cand == j)[0]
        if len(rows) > 1:
            cand[rows[rows != rows[np.argmin(best[rows])]]] = -1
    return cand
