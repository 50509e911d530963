"""Optimal transport with dustbins (SuperGlue's matching layer), in log space with masks.

Given a score matrix S [M, N] and one dustbin score alpha, the couplings are S augmented with a
dustbin row and column that hold alpha. The marginals are SuperGlue's: every real keypoint
carries mass 1, the dustbin of A carries N (it can absorb every keypoint of B) and the dustbin
of B carries M; everything is scaled by 1 / (M + N). Sinkhorn iterations run in log space with
``lax.scan``.

Two implementations of the same iterations: :func:`log_optimal_transport` (log-sum-exps, the
reference) and :func:`optimal_transport_scaling` (matrix-vector products on a row/column
stabilised kernel: ~14x faster forward and backward at 512 keypoints on CPU; the model's
default).

Padding: keypoints beyond the valid counts (masks) carry no mass and are excluded from every
log-sum-exp, so the result for the real keypoints does not depend on the amount of padding.
Padded entries of the output hold ``NEG`` (a large negative finite number, not -inf, so that
masked losses and gradients stay finite).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array
NEG = -1e9  # "log 0" that stays finite in float32 sums
# scaling vectors and kernel products stay inside this range in the scaling domain; beyond it
# float32 gradients (which divide by squares of these) overflow, so the log domain takes over
SAFE_RANGE = (1e-15, 1e15)


def _lse(x: Array, axis: int) -> Array:
    return jax.nn.logsumexp(x, axis=axis)


def _iterate(body, init, iters: int, unroll: int):
    """`iters` applications of ``body(carry) -> carry``: a ``lax.scan`` whose step applies
    `unroll` of them (the remainder after it). The result does not depend on `unroll`;
    onnxruntime pays ~0.4 ms per exported ``Loop`` step on a CPU, so exports unroll (XLA does
    not need it)."""
    def step(carry, _):
        for _ in range(unroll):
            carry = body(carry)
        return carry, None

    carry, _ = jax.lax.scan(step, init, None, length=iters // unroll)
    for _ in range(iters % unroll):
        carry = body(carry)
    return carry


def log_optimal_transport(scores: Array, alpha: Array, iters: int,
                          mask0: Array | None = None, mask1: Array | None = None, unroll: int = 1) -> Array:
    """Log-space Sinkhorn with a dustbin row and column.

    Args:
      scores: [..., M, N] matching scores (float32/float64).
      alpha: [] dustbin score (learnable scalar).
      iters: number of Sinkhorn iterations (static).
      mask0: [..., M] bool, valid rows (default: all). mask1: [..., N] bool, valid columns.
      unroll: iterations per loop step (static; the same result for every value).

    Returns:
      log_P: [..., M + 1, N + 1], the log assignment (rows and columns sum to the marginals
      times M + N, i.e. real rows/columns sum to ~1 in probability; the last row/column are
      the dustbins). Entries of padded rows/columns hold NEG.
    """
    scores = jnp.asarray(scores)
    dtype = scores.dtype
    *batch, M, N = scores.shape
    mask0, mask1 = _masks(scores, mask0, mask1)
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

    def body(carry):
        u, v = carry
        u = jnp.where(row_ok, log_mu - _lse(Z + v[..., None, :], -1), NEG)
        v = jnp.where(col_ok, log_nu - _lse(Z + u[..., :, None], -2), NEG)
        return u, v

    u0 = jnp.zeros((*batch, M + 1), dtype)
    v0 = jnp.zeros((*batch, N + 1), dtype)
    u, v = _iterate(body, (u0, v0), iters, unroll)
    out = Z + u[..., :, None] + v[..., None, :] - norm[..., None, None]
    return jnp.where(ok, out, NEG)


class _Kernel(NamedTuple):
    """The scaling-domain problem of :func:`_scaling`: K = exp(Z - r - c) on valid entries."""

    K: Array        # [..., M+1, N+1]
    logK: Array     # [..., M+1, N+1]
    mu: Array       # [..., M+1] row marginals (0 on padding)
    nu: Array       # [..., N+1] column marginals
    row_ok: Array   # [..., M+1] bool
    col_ok: Array   # [..., N+1] bool
    ok: Array       # [..., M+1, N+1] bool
    norm: Array     # [...] -log(m + n)


def _kernel(scores: Array, alpha: Array, mask0: Array, mask1: Array) -> _Kernel:
    dtype = scores.dtype
    *batch, M, N = scores.shape
    m = jnp.sum(mask0, -1).astype(dtype)
    n = jnp.sum(mask1, -1).astype(dtype)
    alpha = jnp.asarray(alpha, dtype)
    row_ok = jnp.concatenate([mask0, jnp.ones((*batch, 1), bool)], -1)
    col_ok = jnp.concatenate([mask1, jnp.ones((*batch, 1), bool)], -1)
    Z = jnp.concatenate([jnp.concatenate([scores, jnp.broadcast_to(alpha, (*batch, M, 1))], -1),
                         jnp.broadcast_to(alpha, (*batch, 1, N + 1))], -2)
    ok = row_ok[..., :, None] & col_ok[..., None, :]
    Z = jnp.where(ok, Z, NEG)
    r = jax.lax.stop_gradient(jnp.max(Z, -1, keepdims=True))           # [..., M+1, 1]
    c = jax.lax.stop_gradient(jnp.max(Z - r, -2, keepdims=True))       # [..., 1, N+1]
    logK = Z - r - c
    K = jnp.where(ok, jnp.exp(logK), 0.0)

    norm = -jnp.log(jnp.maximum(m + n, 1.0))
    mu = jnp.concatenate([jnp.broadcast_to(jnp.exp(norm)[..., None], (*batch, M)),
                          (jnp.maximum(n, 1.0) * jnp.exp(norm))[..., None]], -1)
    nu = jnp.concatenate([jnp.broadcast_to(jnp.exp(norm)[..., None], (*batch, N)),
                          (jnp.maximum(m, 1.0) * jnp.exp(norm))[..., None]], -1)
    mu = jnp.where(row_ok, mu, 0.0)
    nu = jnp.where(col_ok, nu, 0.0)
    return _Kernel(K, logK, mu, nu, row_ok, col_ok, ok, norm)


def _safe(x, ok):  # double where: padded entries divide by 1, so no 0/0 in the gradient
    return jnp.where(ok, jnp.maximum(x, jnp.finfo(x.dtype).tiny), 1.0)


# K b and K^T a as matmuls (an ONNX export gets MatMul; its Einsum for K^T a is ~15x slower)
def _matvec(K, b):
    return (K @ b[..., None])[..., 0]


def _vecmat(a, K):
    return (a[..., None, :] @ K)[..., 0, :]


def _update_a(k: _Kernel, Kb: Array) -> Array:
    """Row scaling a = mu / (K b) (0 on padding)."""
    return jnp.where(k.row_ok, k.mu / _safe(Kb, k.row_ok), 0.0)


def _update_b(k: _Kernel, a: Array) -> Array:
    """Column scaling b = nu / (K^T a) (0 on padding)."""
    return jnp.where(k.col_ok, k.nu / _safe(_vecmat(a, k.K), k.col_ok), 0.0)


def _finish(k: _Kernel, a: Array, b: Array, Kb: Array | None = None) -> tuple[Array, Array]:
    """(log P, safe) from the scaling vectors: see :func:`_scaling`. `Kb`: K b when the caller
    already has it."""
    K = jax.lax.stop_gradient(k.K)
    Kb = _matvec(K, jax.lax.stop_gradient(b)) if Kb is None else jax.lax.stop_gradient(Kb)
    Ka = _vecmat(jax.lax.stop_gradient(a), K)
    lo, hi = SAFE_RANGE

    def in_range(x, ok):  # every valid entry strictly inside the safe range
        x = jax.lax.stop_gradient(x)
        return jnp.all(~ok | ((x > lo) & (x < hi)))

    good = in_range(Kb, k.row_ok) & in_range(Ka, k.col_ok) & in_range(a, k.row_ok) & in_range(b, k.col_ok)
    log_a = jnp.where(k.row_ok, jnp.log(_safe(a, k.row_ok)), 0.0)
    log_b = jnp.where(k.col_ok, jnp.log(_safe(b, k.col_ok)), 0.0)
    out = k.logK + log_a[..., :, None] + log_b[..., None, :] - k.norm[..., None, None]
    return jnp.where(k.ok, out, NEG), good


def _scaling(scores: Array, alpha: Array, iters: int, mask0: Array, mask1: Array,
             unroll: int = 1) -> tuple[Array, Array]:
    """The scaling-domain iterations (see :func:`optimal_transport_scaling`): (log P, safe),
    where `safe` says that every scaling vector and kernel product stayed inside
    :data:`SAFE_RANGE` (so float32 neither overflows nor underflows, in the forward pass or in
    its gradient)."""
    k = _kernel(scores, alpha, mask0, mask1)

    def body(carry):
        a, b = carry
        a = _update_a(k, _matvec(k.K, b))
        return a, _update_b(k, a)

    a0 = jnp.where(k.row_ok, 1.0, 0.0).astype(scores.dtype)
    b0 = jnp.where(k.col_ok, 1.0, 0.0).astype(scores.dtype)
    a, b = _iterate(body, (a0, b0), iters, unroll)
    # the range check runs once, after the last iteration: the iterates converge from
    # a0 = b0 = 1 (where K b >= 1), so the last ones span the widest range (fuzzed against
    # the gradient by tests/test_robustness.py)
    return _finish(k, a, b)


def _scaling_until(scores: Array, alpha: Array, max_iters: int, tol: float, mask0: Array,
                   mask1: Array) -> tuple[Array, Array, Array]:
    """The iterations of :func:`_scaling`, stopped for each pair as soon as every one of its row
    marginals is within relative error `tol` (the column marginals are exact after each
    iteration), or after `max_iters`: (log P, safe, iterations run per pair [...]). A pair that
    has converged keeps its scaling vectors while the others iterate on, so each pair's result
    is the one it gets alone, whatever else is in the batch. A ``lax.while_loop``: not
    reverse-differentiable. The test costs no extra product: K b, needed by the next
    iteration, is what the row marginals a * (K b) are made of."""
    k = _kernel(scores, alpha, mask0, mask1)
    mu_safe = jnp.where(k.row_ok, k.mu, 1.0)

    def row_error(a, Kb):  # [...] per pair
        return jnp.max(jnp.where(k.row_ok, jnp.abs(a * Kb - k.mu) / mu_safe, 0.0), -1)

    def body(carry):
        a, b, Kb, it, iters, err = carry
        active = err > tol
        a_new = _update_a(k, Kb)
        b_new = _update_b(k, a_new)
        Kb_new = _matvec(k.K, b_new)
        keep = active[..., None]
        return (jnp.where(keep, a_new, a), jnp.where(keep, b_new, b), jnp.where(keep, Kb_new, Kb), it + 1,
                iters + active.astype(jnp.int32), jnp.where(active, row_error(a_new, Kb_new), err))

    def cond(carry):
        return (carry[3] < max_iters) & jnp.any(carry[5] > tol)

    batch = scores.shape[:-2]
    a0 = jnp.where(k.row_ok, 1.0, 0.0).astype(scores.dtype)
    b0 = jnp.where(k.col_ok, 1.0, 0.0).astype(scores.dtype)
    init = (a0, b0, _matvec(k.K, b0), jnp.int32(0), jnp.zeros(batch, jnp.int32),
            jnp.full(batch, jnp.inf, scores.dtype))
    a, b, Kb, _, iters, _ = jax.lax.while_loop(cond, body, init)
    out, good = _finish(k, a, b, Kb)
    return out, good, iters


def _masks(scores, mask0, mask1):
    chex.assert_rank(scores, {2, 3, 4})
    if mask0 is not None:
        chex.assert_shape(mask0, scores.shape[:-1])
    if mask1 is not None:
        chex.assert_shape(mask1, (*scores.shape[:-2], scores.shape[-1]))
    *batch, M, N = scores.shape
    mask0 = jnp.ones((*batch, M), bool) if mask0 is None else jnp.asarray(mask0, bool)
    mask1 = jnp.ones((*batch, N), bool) if mask1 is None else jnp.asarray(mask1, bool)
    return mask0, mask1


def _keep_or_log_domain(out, good, scores, alpha, iters, mask0, mask1, unroll):
    return jax.lax.cond(good, lambda: out,
                        lambda: log_optimal_transport(scores, alpha, iters, mask0, mask1, unroll))


@partial(jax.custom_vjp, nondiff_argnums=(2, 5))
def _guarded(scores, alpha, iters, mask0, mask1, unroll):
    out, good = _scaling(scores, alpha, iters, mask0, mask1, unroll)
    return _keep_or_log_domain(out, good, scores, alpha, iters, mask0, mask1, unroll)


def _guarded_fwd(scores, alpha, iters, mask0, mask1, unroll):
    (out, good), vjp_scaling = jax.vjp(lambda s, a: _scaling(s, a, iters, mask0, mask1, unroll), scores, alpha)
    out = _keep_or_log_domain(out, good, scores, alpha, iters, mask0, mask1, unroll)
    return out, (vjp_scaling, scores, alpha, mask0, mask1, good)


def _guarded_bwd(iters, unroll, res, g):
    vjp_scaling, scores, alpha, mask0, mask1, good = res

    def scaling():
        return vjp_scaling((g, np.zeros((), jax.dtypes.float0)))

    def logdom():  # the rare fallback recomputes its forward pass here
        _, vjp = jax.vjp(lambda s, a: log_optimal_transport(s, a, iters, mask0, mask1, unroll), scores, alpha)
        return vjp(g)

    d_scores, d_alpha = jax.lax.cond(good, scaling, logdom)
    return d_scores, d_alpha, None, None


_guarded.defvjp(_guarded_fwd, _guarded_bwd)


def optimal_transport_scaling(scores: Array, alpha: Array, iters: int,
                              mask0: Array | None = None, mask1: Array | None = None, unroll: int = 1) -> Array:
    """The same transport as :func:`log_optimal_transport`, iterated in the scaling domain,
    with a guard: if any scaling vector or kernel product of the batch leaves
    :data:`SAFE_RANGE` (score spreads beyond float32's exponent range, e.g. ~300 for random
    scores), the whole batch is computed by :func:`log_optimal_transport` instead, forward and
    backward, so neither the result nor its gradient is ever inexact or NaN. The guard costs a
    few reductions after the last iteration.

    P = diag(a) K diag(b) with K = exp(Z - r - c): r_i is the row maximum of the couplings Z and
    c_j the column maximum of Z - r, so every row and column of K holds a 1 and nothing
    overflows; entries more than ~87 below their row maximum underflow to 0 (probabilities
    below 1e-38 of the row's best). Each iteration is then two matrix-vector products instead
    of two log-sum-exps over the whole matrix, and the backward pass stores vectors, not
    matrices. Returns log P like :func:`log_optimal_transport` (agreement ~1e-5 in float32).

    Args/returns: as :func:`log_optimal_transport`.
    """
    scores = jnp.asarray(scores)
    mask0, mask1 = _masks(scores, mask0, mask1)
    return _guarded(scores, jnp.asarray(alpha, scores.dtype), iters, mask0, mask1, unroll)


def scaling_is_safe(scores: Array, alpha: Array, iters: int,
                    mask0: Array | None = None, mask1: Array | None = None) -> Array:
    """Whether :func:`optimal_transport_scaling` keeps the scaling domain for these inputs
    (False: it falls back to the log domain). A [] bool array."""
    scores = jnp.asarray(scores)
    mask0, mask1 = _masks(scores, mask0, mask1)
    return _scaling(scores, jnp.asarray(alpha, scores.dtype), iters, mask0, mask1)[1]


def optimal_transport_until_converged(scores: Array, alpha: Array, max_iters: int, tolerance: float,
                                      mask0: Array | None = None, mask1: Array | None = None
                                      ) -> tuple[Array, Array]:
    """:func:`optimal_transport_scaling` for inference: the same iterations, stopped once they
    have converged.

    Each pair's iterations stop as soon as every one of its real rows' marginals is within
    relative error `tolerance` of its target (each iteration ends on the column update, so the
    column marginals are exact), or after `max_iters`. Its result is then what the fixed-count
    transport gives after that many iterations, whatever else is in the batch. A ``lax.while_loop``, so it
    cannot be reverse-differentiated: training runs the fixed count. Inputs outside the scaling
    domain's safe range get the log-domain transport with `max_iters` iterations, as in
    :func:`optimal_transport_scaling`.

    Args:
      scores, alpha, mask0, mask1: as :func:`log_optimal_transport`.
      max_iters: most iterations (static).
      tolerance: the largest relative row-marginal error accepted, > 0 (e.g. 1e-3: every real
        keypoint's total probability within 0.1 % of 1).

    Returns:
      (log_P [..., M + 1, N + 1] as :func:`log_optimal_transport`, iterations run per pair:
      [...] int32).
    """
    if not tolerance > 0:
        raise ValueError(f"tolerance: expected a positive relative error, got {tolerance!r}")
    scores = jnp.asarray(scores)
    mask0, mask1 = _masks(scores, mask0, mask1)
    alpha = jnp.asarray(alpha, scores.dtype)
    out, good, iters = _scaling_until(scores, alpha, max_iters, tolerance, mask0, mask1)
    out = jax.lax.cond(good, lambda: out, lambda: log_optimal_transport(scores, alpha, max_iters, mask0, mask1))
    return out, jnp.where(good, iters, max_iters)
