"""Matching metrics against ground-truth labels, and simple descriptor baselines.

Counting (per pair, over keypoints of image A that are not IGNOREd by the GT):
TP = predicted match equal to the GT match; FP = a predicted match that is not the GT match
(the keypoint is unmatched in the GT, or matched to another keypoint); FN = a GT match that was
not predicted. P = TP / (TP + FP), R = TP / (TP + FN), F1 = 2PR / (P + R); sums over pairs
before dividing (micro average), 0 where a denominator is 0.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxglue.groundtruth import IGNORE


class MatchCounts(NamedTuple):
    tp: int
    fp: int
    fn: int

    def __add__(self, other):  # type: ignore[override]
        return MatchCounts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn)

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0


def match_counts(pred_matches0: np.ndarray, gt_matches0: np.ndarray, mask0: np.ndarray | None = None) -> MatchCounts:
    """TP/FP/FN of predicted matches [N] (-1 = none) against GT labels [N] (j / -1 / -2)."""
    pred, gt = np.asarray(pred_matches0), np.asarray(gt_matches0)
    keep = gt != IGNORE
    if mask0 is not None:
        keep &= np.asarray(mask0, bool)
    pred, gt = pred[keep], gt[keep]
    has_pred, has_gt = pred >= 0, gt >= 0
    tp = int(np.sum(has_pred & (pred == gt)))
    fp = int(np.sum(has_pred & (pred != gt)))
    fn = int(np.sum(has_gt & (pred != gt)))
    return MatchCounts(tp, fp, fn)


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
