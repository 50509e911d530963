"""Training losses on the log assignment: SuperGlue's matching loss and the paper's projection loss.

Ground-truth labels per keypoint (glue-factory's convention):
``gt_matches0[i] = j >= 0`` matched to j, ``-1`` unmatched (should go to the dustbin),
``-2`` ignored (no depth, or ambiguous: between the positive and negative thresholds).
Padding is excluded by the masks; every loss is a per-pair value [B] with finite gradients,
also for pairs without positives or without negatives.

Matching loss:   L = 2 L_pos + L_neg
  L_pos = -mean_{(i,j) in M} log P_ij
  L_neg = -(sum_{i in I} log P_i,bin + sum_{j in J} log P_bin,j) / (|I| + |J|)
Projection loss: positives are mutual minima of the GT reprojection distance with
  d_ij < margin; L_pos = -mean exp(th - d_ij) log P_ij over them; negatives as above over the
  unmatched keypoints that are not positives; L = 2 L_pos + L_neg.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

Array = jax.Array
UNMATCHED, IGNORE = -1, -2


def _safe_mean(total: Array, count: Array) -> Array:
    return total / jnp.maximum(count, 1)


def negative_loss(log_P: Array, neg0: Array, neg1: Array) -> Array:
    """-(sum log P_i,bin over neg0 + sum log P_bin,j over neg1) / count.  [B, N+1, M+1] -> [B]."""
    bin0 = log_P[:, :-1, -1]  # [B, N]
    bin1 = log_P[:, -1, :-1]  # [B, M]
    total = jnp.sum(jnp.where(neg0, bin0, 0.0), -1) + jnp.sum(jnp.where(neg1, bin1, 0.0), -1)
    return -_safe_mean(total, jnp.sum(neg0, -1) + jnp.sum(neg1, -1))


def _check_loss_shapes(log_P, gt_matches0, gt_matches1, mask0, mask1, dist=None) -> None:
    B, N1, M1 = log_P.shape
    chex.assert_shape([gt_matches0, mask0], (B, N1 - 1))
    chex.assert_shape([gt_matches1, mask1], (B, M1 - 1))
    if dist is not None:
        chex.assert_shape(dist, (B, N1 - 1, M1 - 1))


def matching_loss(log_P: Array, gt_matches0: Array, gt_matches1: Array,
                  mask0: Array, mask1: Array) -> Array:
    """SuperGlue's loss (2 positive + negative).

    Args:
      log_P: [B, N+1, M+1] log assignment.
      gt_matches0: [B, N] int (j, -1 unmatched, -2 ignored); gt_matches1: [B, M].
      mask0: [B, N], mask1: [B, M] bool (padding False).

    Returns:
      loss: [B].
    """
    _check_loss_shapes(log_P, gt_matches0, gt_matches1, mask0, mask1)
    pos0 = (gt_matches0 >= 0) & mask0
    j = jnp.clip(gt_matches0, 0, log_P.shape[2] - 2)
    lp = jnp.take_along_axis(log_P[:, :-1, :-1], j[..., None], 2)[..., 0]  # [B, N]
    l_pos = -_safe_mean(jnp.sum(jnp.where(pos0, lp, 0.0), -1), jnp.sum(pos0, -1))
    neg0 = (gt_matches0 == UNMATCHED) & mask0
    neg1 = (gt_matches1 == UNMATCHED) & mask1
    return 2.0 * l_pos + negative_loss(log_P, neg0, neg1)


def projection_positives(dist: Array, mask0: Array, mask1: Array, margin: float) -> Array:
    """Mutual minima of the GT reprojection distance below `margin`.  dist: [B, N, M] px -> bool."""
    dist = jnp.asarray(dist)
    big = jnp.asarray(jnp.finfo(dist.dtype).max / 4, dist.dtype)
    d = jnp.where(mask0[:, :, None] & mask1[:, None, :] & jnp.isfinite(dist), dist, big)
    row_min = jnp.argmin(d, 2)  # [B, N]
    col_min = jnp.argmin(d, 1)  # [B, M]
    N, M = d.shape[1], d.shape[2]
    is_row_min = jax.nn.one_hot(row_min, M, dtype=bool)
    is_col_min = jnp.swapaxes(jax.nn.one_hot(col_min, N, dtype=bool), 1, 2)
    return is_row_min & is_col_min & (d < margin)


def projection_loss(log_P: Array, dist: Array, gt_matches0: Array, gt_matches1: Array,
                    mask0: Array, mask1: Array, th: float = 3.0, margin: float = 10.0) -> Array:
    """The paper's projection loss.

    Args:
      log_P: [B, N+1, M+1].
      dist: [B, N, M] GT reprojection distance in pixels (inf where undefined, e.g. no depth).
      gt_matches0, gt_matches1: labels as in :func:`matching_loss` (only -1 is used, for the
        negatives).
      mask0, mask1: padding masks.
      th: distance (px) at which the positive weight exp(th - d) is 1.
      margin: positives are mutual minima with d < margin (px).

    Returns:
      loss: [B].
    """
    _check_loss_shapes(log_P, gt_matches0, gt_matches1, mask0, mask1, dist)
    pos = projection_positives(dist, mask0, mask1, margin)  # [B, N, M]
    d = jnp.where(pos, dist, 0.0)
    w = jnp.where(pos, jnp.exp(th - d), 0.0)
    lp = log_P[:, :-1, :-1]
    l_pos = -_safe_mean(jnp.sum(w * jnp.where(pos, lp, 0.0), (1, 2)), jnp.sum(pos, (1, 2)))
    neg0 = (gt_matches0 == UNMATCHED) & mask0 & ~jnp.any(pos, 2)
    neg1 = (gt_matches1 == UNMATCHED) & mask1 & ~jnp.any(pos, 1)
    return 2.0 * l_pos + negative_loss(log_P, neg0, neg1)
