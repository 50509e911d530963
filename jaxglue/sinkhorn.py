"""Optimal transport with dustbins (SuperGlue's matching layer), in log space with masks.

Given a score matrix S [M, N] and one dustbin score alpha, the couplings are S augmented with a
dustbin row and column that hold alpha. The marginals are SuperGlue's: every real keypoint
carries mass 1, the dustbin of A carries N (it can absorb every keypoint of B) and the dustbin
of B carries M; everything is scaled by 1 / (M + N). Sinkhorn iterations run in log space with
``lax.scan``.

Padding: keypoints beyond the valid counts (masks) carry no mass and are excluded from every
log-sum-exp, so the result for the real keypoints does not depend on the amount of padding.
Padded entries of the output hold ``NEG`` (a large negative finite number, not -inf, so that
masked losses and gradients stay finite).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array
NEG = -1e9  # "log 0" that stays finite in float32 sums


def _lse(x: Array, axis: int) -> Array:
    return jax.nn.logsumexp(x, axis=axis)


def log_optimal_transport(scores: Array, alpha: Array, iters: int,
                          mask0: Array | None = None, mask1: Array | None = None) -> Array:
    """Log-space Sinkhorn with a dustbin row and column.

    Args:
      scores: [..., M, N] matching scores (float32/float64).
      alpha: [] dustbin score (learnable scalar).
      iters: number of Sinkhorn iterations (static).
      mask0: [..., M] bool, valid rows (default: all). mask1: [..., N] bool, valid columns.

    Returns:
      log_P: [..., M + 1, N + 1], the log assignment (rows and columns sum to the marginals
      times M + N, i.e. real rows/columns sum to ~1 in probability; the last row/column are
      the dustbins). Entries of padded rows/columns hold NEG.
    """
    scores = jnp.asarray(scores)
    dtype = scores.dtype
    *batch, M, N = scores.shape
    mask0 = jnp.ones((*batch, M), bool) if mask0 is None else jnp.asarray(mask0, bool)
    mask1 = jnp.ones((*batch, N), bool) if mask1 is None else jnp.asarray(mask1, bool)
    m = jnp.sum(mask0, -1).astype(dtype)  # [...] valid counts
    n = jnp.sum(mask1, -1).astype(dtype)
    alpha = jnp.asarray(alpha, dtype)

    row_ok = jnp.concatenate([mask0, jnp.ones((*batch, 1), bool)], -1)  # [..., M+1]
    col_ok = jnp.concatenate([mask1, jnp.ones((*batch, 1), bool)], -1)  # [..., N+1]
    bins0 = jnp.broadcast_to(alpha, (*batch, M, 1))
    bins1 = jnp.broadcast_to(alpha, (*batch, 1, N + 1))
    Z = jnp.concatenate([jnp.concatenate([scores, bins0], -1), bins1], -2)
    ok = row_ok[..., :, None] & col_ok[..., None, :]
    Z = jnp.where(ok, Z, NEG)

    # marginals; max(., 1) keeps log finite for an empty side (its output is all dustbin)
    norm = -jnp.log(jnp.maximum(m + n, 1.0))
    log_mu = jnp.concatenate([jnp.broadcast_to(norm[..., None], (*batch, M)),
                              (jnp.log(jnp.maximum(n, 1.0)) + norm)[..., None]], -1)
    log_nu = jnp.concatenate([jnp.broadcast_to(norm[..., None], (*batch, N)),
                              (jnp.log(jnp.maximum(m, 1.0)) + norm)[..., None]], -1)
    log_mu = jnp.where(row_ok, log_mu, NEG)
    log_nu = jnp.where(col_ok, log_nu, NEG)

    def body(carry, _):
        u, v = carry
        u = jnp.where(row_ok, log_mu - _lse(Z + v[..., None, :], -1), NEG)
        v = jnp.where(col_ok, log_nu - _lse(Z + u[..., :, None], -2), NEG)
        return (u, v), None

    u0 = jnp.zeros((*batch, M + 1), dtype)
    v0 = jnp.zeros((*batch, N + 1), dtype)
    (u, v), _ = jax.lax.scan(body, (u0, v0), None, length=iters)
    out = Z + u[..., :, None] + v[..., None, :] - norm[..., None, None]
    return jnp.where(ok, out, NEG)
