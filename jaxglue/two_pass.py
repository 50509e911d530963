"""Matching without a motion estimate, in two passes: the model's own matches give the geometry.

A SLAM front end that lost its IMU, a relocalisation query or an offline pair has no motion
estimate. ``jaxglue.match(prior=None)`` then runs the cross steps without spatial information,
and the model is little better than its descriptors. Geometry does not depend on appearance,
so the classical remedy (guided matching, Hartley & Zisserman 11.8) carries over:

1. match without a prior (``jaxglue.match(..., prior=None)``);
2. fit a fundamental matrix to those matches with RANSAC (OpenCV's MAGSAC++);
3. match again with the epipolar prior of that F (:func:`jaxglue.prior.prior_from_fundamental`):
   each keypoint's line in the other image, as a band a few pixels wide.

Nothing but the keypoints and descriptors is needed (no intrinsics, pose or depth). When the
first pass gives too few matches or RANSAC too few inliers, the first pass's result is returned
and :class:`TwoPassInfo` says why. The second pass costs one more ``match`` call (the same
compiled code as a call with an epipolar prior) plus ~1-5 ms of RANSAC.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from jaxglue.api import MatchResult, _image_sizes, match
from jaxglue.model import MatcherParams
from jaxglue.prior import prior_from_fundamental


@dataclasses.dataclass(frozen=True)
class TwoPassConfig:
    """How the geometry of the first pass becomes the prior of the second."""

    # first-pass matches above this confidence feed RANSAC (None: the call's threshold,
    # else the model's match_threshold)
    first_threshold: float | None = None
    ransac_px: float = 1.5          # RANSAC inlier threshold (px, distance to the epipolar line)
    ransac_confidence: float = 0.999
    ransac_iterations: int = 2000
    # fewer first-pass matches or RANSAC inliers than this: the first pass is the answer
    min_inliers: int = 15
    band_px: float = 2.0            # the epipolar band's standard deviation across the line (px)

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


class TwoPassInfo(NamedTuple):
    """What the two passes did.

    second_pass: whether the returned matches are the second pass's.
    F_AB: [3, 3] the fundamental matrix (p_B^T F p_A = 0) that built the second pass's prior,
      None if there was no second pass.
    first_matches: the first pass's match count (above ``first_threshold``).
    inliers: RANSAC inliers among them (0 if RANSAC did not run).
    reason: why there was no second pass ("" if there was one).
    first: the first pass's :class:`~jaxglue.api.MatchResult`.
    """

    second_pass: bool
    F_AB: np.ndarray | None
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


def match_two_pass(params: MatcherParams, kpts: Sequence[np.ndarray], desc: Sequence[np.ndarray], *,
                   image_size, scores: Sequence[np.ndarray] | None = None, threshold: float | None = None,
                   config: TwoPassConfig = TwoPassConfig()) -> tuple[MatchResult, TwoPassInfo]:
    """Match two images without a motion estimate: a first pass with ``prior=None``, then a
    second with the epipolar prior of the fundamental matrix RANSAC fits to the first's matches.

    Args: as :func:`jaxglue.match` (``prior`` is what this function makes); `config` sets the
    RANSAC and the band (:class:`TwoPassConfig`). The model must use a prior
    (``params.config.uses_prior``): a model without one would match the same way twice.

    Returns:
      (result, info): the second pass's :class:`~jaxglue.api.MatchResult` (or the first's,
      when ``info.second_pass`` is False) and a :class:`TwoPassInfo`.
    """
    if not isinstance(params, MatcherParams):
        raise TypeError(f"params: expected MatcherParams (jaxglue.load / jaxglue.init), got {type(params).__name__}")
    if not params.config.uses_prior:
        raise ValueError("params: this model has no prior (attention='none'); a second pass would repeat the "
                         "first, use jaxglue.match")
    first = match(params, kpts, desc, None, image_size=image_size, scores=scores, threshold=threshold)
    kA, kB = (np.asarray(k, np.float32) for k in kpts)
    t_first = config.first_threshold
    if t_first is None:
        t_first = params.config.match_threshold if threshold is None else threshold
    keep = (first.matches0 >= 0) & (first.matching_scores0 > t_first)
    idx = np.flatnonzero(keep)
    n_first = len(idx)
    if n_first < config.min_inliers:
        return first, TwoPassInfo(False, None, n_first, 0, f"{n_first} first-pass matches < "
                                  f"min_inliers={config.min_inliers}", first)
    F, inl = fit_fundamental(kA[idx], kB[first.matches0[idx]], config)
    n_inl = int(inl.sum())
    if F is None or n_inl < config.min_inliers:
        why = "RANSAC found no fundamental matrix" if F is None else \
            f"{n_inl} RANSAC inliers < min_inliers={config.min_inliers}"
        return first, TwoPassInfo(False, None, n_first, n_inl, why, first)
    size_A, size_B = _image_sizes(image_size)
    prior = prior_from_fundamental(kA, kB, F, size_A, size_B, config.band_px)
    second = match(params, kpts, desc, prior, image_size=image_size, scores=scores, threshold=threshold)
    return second, TwoPassInfo(True, F, n_first, n_inl, "", first)

