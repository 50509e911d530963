"""What the matcher consumes: :class:`PairBatch`, B pairs padded to N / M keypoints.

A low module (only the prior below it), so that data loaders build batches without importing
the model.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from jaxglue.prior import Prior

Array = jax.Array


class PairBatch(NamedTuple):
    """B pairs, padded to N (image 0) and M (image 1) keypoints, as the model consumes them.

    kpts0: [B, N, 2] pixels; kpts1: [B, M, 2].  desc0: [B, N, C]; desc1: [B, M, C].
    scores0: [B, N], scores1: [B, M] detection scores (1.0 when unknown).
    mask0: [B, N], mask1: [B, M] bool, True for real keypoints.
    size0, size1: [B, 2] image sizes (H, W) in pixels.
    prior: a batched :class:`~jaxglue.prior.Prior` (pred_AB [B, N, 2], ...) built for these
      keypoints and sizes, or None (no motion estimate). The model derives the squared
      distances from it, and the self prior from the keypoints.
    """

    kpts0: Array
    kpts1: Array
    desc0: Array
    desc1: Array
    scores0: Array
    scores1: Array
    mask0: Array
    mask1: Array
    size0: Array
    size1: Array
    prior: Prior | None = None
