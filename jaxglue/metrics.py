"""Matching metrics: counts against ground-truth labels, and label-free geometric checks.

Counting (per pair, over keypoints of image A that are not IGNOREd by the GT):
TP = predicted match equal to the GT match; FP = a predicted match that is not the GT match
(the keypoint is unmatched in the GT, or matched to another keypoint); FN = a GT match that was
not predicted. P = TP / (TP + FP), R = TP / (TP + FN), F1 = 2PR / (P + R); sums over pairs
before dividing (micro average), 0 where a denominator is 0.

Which wrong predictions are FPs is the ignore rule (``ignore``): "a_only" (glue-factory's
matcher metrics, the ``project`` protocol) lets only A's label decide; "either" (the
``standard`` protocol, :mod:`jaxglue.protocol`) also drops a wrong prediction whose target in B
is IGNOREd, since nothing is known about B's keypoint there (no depth, or between the
thresholds), so calling the match wrong would be a guess.

Keypoints that share a position (``duplicates="position"``, :func:`match_counts_by_position`):
SIFT repeats 14-19 % of its positions with a second orientation, and a position-based label can
pair only one row of each such group, so with ``match_counts`` F1 depends on the rows' order
(docs/evaluation.md). Counted by position, a prediction is correct when it lands on any row at
the GT partner's position, and a group pair with a GT match holds min(|group in A|, |group in
B|) positives: the counts no longer depend on the order of duplicate rows.

Label-free checks need no depth at the keypoints and count every predicted match: a match is
*epipolar-correct* when its symmetric epipolar distance under the GT pose is below 5e-4 in
normalised image coordinates (SuperGlue's ScanNet protocol), or, for homography pairs, when
the GT homography maps it to within 3 px.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxglue.groundtruth import IGNORE

IGNORE_RULES = ("a_only", "either")
EPIPOLAR_THRESHOLD = 5e-4     # SuperGlue's ScanNet threshold on symmetric_epipolar_error
HOMOGRAPHY_CORRECT_PX = 3.0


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


def match_counts(pred_matches0: np.ndarray, gt_matches0: np.ndarray, mask0: np.ndarray | None = None,
                 gt_matches1: np.ndarray | None = None, ignore: str = "a_only") -> MatchCounts:
    """TP/FP/FN of predicted matches [N] (-1 = none) against GT labels [N] (j / -1 / -2).

    ignore: "a_only" (only A's label decides) or "either" (a wrong prediction into a keypoint
    of B whose label gt_matches1 [M] is IGNORE is neither TP nor FP; needs gt_matches1).
    """
    if ignore not in IGNORE_RULES:
        raise ValueError(f"ignore: expected one of {IGNORE_RULES}, got {ignore!r}")
    pred, gt = np.asarray(pred_matches0), np.asarray(gt_matches0)
    if pred.shape != gt.shape:
        raise ValueError(f"pred_matches0 {pred.shape} and gt_matches0 {gt.shape}: expected the same [N]")
    keep = gt != IGNORE
    if mask0 is not None:
        keep &= np.asarray(mask0, bool)
    if ignore == "either":
        if gt_matches1 is None:
            raise ValueError("gt_matches1: B's labels [M] are needed for ignore='either'")
        gt1 = np.asarray(gt_matches1)
        if len(pred) and pred.max(initial=-1) >= len(gt1):
            raise ValueError(f"pred_matches0: index {int(pred.max())} out of range for gt_matches1 [{len(gt1)}]")
        into_ignored = (pred >= 0) & (pred != gt) & (gt1[np.maximum(pred, 0)] == IGNORE)
        # the prediction is dropped, not the keypoint: a GT match it misses is still an FN
        pred = np.where(into_ignored, -1, pred)
    pred, gt = pred[keep], gt[keep]
    has_pred, has_gt = pred >= 0, gt >= 0
    tp = int(np.sum(has_pred & (pred == gt)))
    fp = int(np.sum(has_pred & (pred != gt)))
    fn = int(np.sum(has_gt & (pred != gt)))
    return MatchCounts(tp, fp, fn)


def position_groups(kpts: np.ndarray) -> np.ndarray:
    """[N] the first row at each row's exact (x, y) position: rows that share a position (SIFT's
    duplicates with another orientation) share the id, every other row is its own."""
    k = np.ascontiguousarray(np.asarray(kpts, np.float32).reshape(-1, 2))
    if len(k) == 0:
        return np.zeros(0, np.int64)
    _, first, inverse = np.unique(k.view(np.dtype((np.void, 8))).ravel(), return_index=True, return_inverse=True)
    return first[inverse.ravel()].astype(np.int64)


def match_counts_by_position(pred_matches0: np.ndarray, gt_matches0: np.ndarray, kpts0: np.ndarray,
                             kpts1: np.ndarray, gt_matches1: np.ndarray | None = None,
                             ignore: str = "a_only") -> MatchCounts:
    """TP/FP/FN as :func:`match_counts`, with the rows that share a position counted as one place.

    A row of A whose position group holds a GT match (i -> j) is right when its prediction lands
    on any row of B at j's position, wrong when it lands elsewhere (an FP, or dropped under
    ``ignore="either"`` when that B row is IGNOREd); such a group pair holds min(|A group|,
    |B group|) positives, and its unfilled ones are FNs (so the counts do not depend on which
    duplicate row the labels picked). Predictions beyond that capacity (two rows of A on one B
    row) are FPs. Rows of A outside such groups are counted as in :func:`match_counts`.

    Args:
      pred_matches0, gt_matches0: [N] as :func:`match_counts`; kpts0 [N, 2], kpts1 [M, 2] the
      pixel positions the labels were made for; gt_matches1 [M] (for ``ignore="either"``).
    """
    if ignore not in IGNORE_RULES:
        raise ValueError(f"ignore: expected one of {IGNORE_RULES}, got {ignore!r}")
    pred, gt = np.asarray(pred_matches0), np.asarray(gt_matches0)
    g0, g1 = position_groups(kpts0), position_groups(kpts1)
    if pred.shape != gt.shape or len(g0) != len(gt):
        raise ValueError(f"pred_matches0 {pred.shape}, gt_matches0 {gt.shape} and kpts0 [{len(g0)}]: expected the same [N]")
    if len(pred) and max(pred.max(initial=-1), gt.max(initial=-1)) >= len(g1):
        raise ValueError(f"pred_matches0 / gt_matches0: an index beyond kpts1 [{len(g1)}]")
    if ignore == "either" and gt_matches1 is None:
        raise ValueError("gt_matches1: B's labels [M] are needed for ignore='either'")
    # the B group each A group's GT match lands in (-1: the group has none)
    target = np.full(len(g0), -1, np.int64)
    pos = gt >= 0
    target[g0[pos]] = g1[gt[pos]]
    T = target[g0]                                   # per row of A
    grouped = T >= 0
    has_pred = pred >= 0
    P = np.where(has_pred, g1[np.maximum(pred, 0)], -1)
    # rows outside GT groups: the usual rule
    rest = match_counts(np.where(grouped, -1, pred), np.where(grouped, IGNORE, gt), gt_matches1=gt_matches1,
                        ignore=ignore)
    right = grouped & has_pred & (P == T)
    wrong = grouped & has_pred & (P != T)
    if ignore == "either":
        wrong &= np.asarray(gt_matches1)[np.maximum(pred, 0)] != IGNORE
    groups = np.unique(g0[grouped])                  # one A group per GT match
    cap = np.minimum(np.bincount(g0, minlength=len(g0))[groups], np.bincount(g1, minlength=len(g1))[target[groups]])
    hits = np.bincount(g0[right], minlength=len(g0))[groups]
    tp = np.minimum(hits, cap)
    return MatchCounts(rest.tp + int(tp.sum()), rest.fp + int(wrong.sum()) + int((hits - tp).sum()),
                       rest.fn + int((cap - tp).sum()))


def _normalised(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[M, 2] pixels -> [M, 3] homogeneous normalised coordinates K^-1 [x, y, 1]."""
    k = np.asarray(kpts, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    return np.stack([(k[:, 0] - K[0, 2]) / K[0, 0], (k[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(k))], 1)


def symmetric_epipolar_error(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                             T_01: np.ndarray) -> np.ndarray:
    """[M] symmetric squared epipolar distance of matched points kpts0 [M, 2] <-> kpts1 [M, 2]
    (pixels) under the motion T_01 [4, 4] (X_1 = R X_0 + t), in normalised coordinates:
    (x1' E x0)^2 (1 / |(E x0)_12|^2 + 1 / |(E' x1)_12|^2) with E = [t]x R, SuperGlue's
    definition (its threshold 5e-4 applies to this value). Scale-free in t; with t = 0
    (pure rotation) the epipolar geometry is undefined and every value is nan."""
    x0, x1 = _normalised(kpts0, K0), _normalised(kpts1, K1)
    if len(x0) != len(x1):
        raise ValueError(f"kpts0 [{len(x0)}] and kpts1 [{len(x1)}]: expected matched rows")
    T = np.asarray(T_01, np.float64)
    t = T[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    E = tx @ T[:3, :3]
    Ex0 = x0 @ E.T          # epipolar lines in image 1
    Etx1 = x1 @ E           # epipolar lines in image 0
    r = np.sum(x1 * Ex0, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return r * r * (1.0 / (Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2) + 1.0 / (Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2))


def epipolar_correct(pred_matches0: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray,
                     K1: np.ndarray, T_01: np.ndarray, threshold: float = EPIPOLAR_THRESHOLD) -> tuple[int, int]:
    """(correct, predicted): how many of the predicted matches [N] (-1 = none) have a
    symmetric epipolar error below `threshold` under the GT motion T_01, and how many there are."""
    m0 = np.asarray(pred_matches0)
    i = np.nonzero(m0 >= 0)[0]
    if len(i) == 0:
        return 0, 0
    e = symmetric_epipolar_error(np.asarray(kpts0)[i], np.asarray(kpts1)[m0[i]], K0, K1, T_01)
    return int(np.sum(e < threshold)), int(len(i))


def homography_correct(pred_matches0: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray, H_01: np.ndarray,
                       px: float = HOMOGRAPHY_CORRECT_PX) -> tuple[int, int]:
    """(correct, predicted): predicted matches [N] whose kpts0 maps under H_01 [3, 3] to within
    `px` pixels of its kpts1 partner, and the number of predicted matches."""
    m0 = np.asarray(pred_matches0)
    i = np.nonzero(m0 >= 0)[0]
    if len(i) == 0:
        return 0, 0
    p = np.asarray(kpts0, np.float64)[i]
    q = np.asarray(kpts1, np.float64)[m0[i]]
    w = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.asarray(H_01, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(w[:, :2] / w[:, 2:] - q, axis=1)
    return int(np.sum(err < px)), int(len(i))
