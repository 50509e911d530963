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
