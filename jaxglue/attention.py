"""Attention with the spatial log-prior, as pure functions (the model's layers call these).

Three modes (the paper's Eq. for alpha_ij, per head, with the usual 1/sqrt(d) scale):

* ``"none"``: alpha_ij = softmax_j(q_i.k_j / sqrt(d))                         (SuperGlue)
* ``"direct"``: alpha_ij = softmax_j((1 + s_ij) q_i.k_j / sqrt(d)), s_ij = exp(-d2_ij / sigma),
  sigma fixed (0.1 in normalised units).
* ``"probabilistic"``: alpha_ij = softmax_j(q_i.k_j / sqrt(d) - d2_ij / sigma), sigma > 0
  trainable per layer and step: the prior enters as an additive log-prior (the paper's method).

Rows of the prior without information (``prior_valid`` False) use plain attention in every
mode. Keys outside ``key_mask`` (padding) get no weight; a query with no valid key at all gets
a zero message instead of a uniform average over padding.

Large logits ([N, M] of at least ``CHUNK_MIN_ELEMENTS`` per image, e.g. 2048 x 2048) are
computed ``CHUNK_ROWS`` query rows at a time (:func:`attend_in_chunks`), each chunk's prior
distances computed inside it from the rows' predictions: a softmax row depends only on its own
logits, so the messages are the same (to float32 rounding), and each chunk's [c, M] arrays
stay in the CPU's cache instead of streaming [N, M] arrays through memory several times
(docs/speed.md, 2026-12-24).
"""

from __future__ import annotations

from typing import Any, Callable, Literal, NamedTuple

import chex
import jax
import jax.numpy as jnp

from jaxglue.precision import bmm

Array = jax.Array
Mode = Literal["none", "direct", "probabilistic"]
MODES: tuple[str, ...] = ("none", "direct", "probabilistic")
# the prior's log-weight -d2/sigma is clipped to [-PRIOR_BIAS_MAX, 0]: exp(-1e4) is already 0
# next to any attention logit, and a clip keeps a far prior (d2/sigma -> 1e9 or inf) finite
# and below no other key; padded keys get -inf, so they never win over a prior-biased key
PRIOR_BIAS_MAX = 1e4
# query rows per chunk, and the size of one image's logits [N, M] from which attention is
# computed in chunks (measured on a 2-core AVX2 EPYC, docs/speed.md: at 2048 x 2048 one call
# takes 0.6x the time in chunks of 256 rows; at 1024 x 1024 and below, where the logits fit in
# the cache anyway, chunks are slower)
CHUNK_ROWS = 256
CHUNK_MIN_ELEMENTS = 1536 * 1536


class RowPrior(NamedTuple):
    """The prior of one attention call as a function of its query rows, so that a chunk of rows
    can compute its own distances: ``d2_of_rows(rows)`` is d2 [B, N, M] (see
    :func:`attention_logits`), and the same function of a chunk of rows (every array of
    `rows` sliced along axis 1) is that chunk's rows of d2."""

    rows: Any                               # pytree of [B, N, ...] arrays, one row per query
    d2_of_rows: Callable[[Any], Array]      # rows [B, c, ...] -> d2 [B, c, M]
    valid: Array | None = None              # [B, N] bool: rows that carry a prediction
    # d2 [B, N, M] computed once, for the steps that read the whole matrix (XLA drops it
    # when only chunks are read)
    full: Array | None = None

    def d2(self) -> Array:
        """[B, N, M] the whole matrix."""
        return self.d2_of_rows(self.rows) if self.full is None else self.full

    def with_full(self) -> "RowPrior":
        """The same prior holding its whole matrix, computed once."""
        return self._replace(full=self.d2_of_rows(self.rows))


def chunk_rows_for(n_queries: int, n_keys: int) -> int | None:
    """Query rows per chunk for [n_queries, n_keys] logits, or None: one piece (small logits,
    or a row count that CHUNK_ROWS does not divide)."""
    if n_queries * n_keys < CHUNK_MIN_ELEMENTS or n_queries % CHUNK_ROWS:
        return None
    return CHUNK_ROWS


def split_heads(x: Array, heads: int) -> Array:
    """[B, N, D] -> [B, heads, N, D // heads]; channel c = h * (D // heads) + d."""
    B, N, D = x.shape
    return x.reshape(B, N, heads, D // heads).transpose(0, 2, 1, 3)


def merge_heads(x: Array) -> Array:
    """[B, heads, N, dh] -> [B, N, heads * dh] (inverse of :func:`split_heads`)."""
    B, H, N, dh = x.shape
    return x.transpose(0, 2, 1, 3).reshape(B, N, H * dh)


def attention_logits(q: Array, k: Array, mode: Mode, d2: Array | None = None,
                     prior_valid: Array | None = None, sigma: Array | float | None = None,
                     compute_dtype: str = "float32") -> Array:
    """Attention logits with the prior.

    Args:
      q: [B, H, N, dh] queries; k: [B, H, M, dh] keys.
      mode: "none", "direct" or "probabilistic".
      d2: [B, N, M] squared normalised prior distances (shared by all heads); None = no prior.
      prior_valid: [B, N] bool, rows of d2 that carry information (default: all).
      sigma: prior width (> 0), a scalar.
      compute_dtype: dtype of the q.k product's inputs (accumulated in float32).

    Returns:
      logits: [B, H, N, M] float32 (before key masking and softmax).
    """
    chex.assert_rank([q, k], 4)
    chex.assert_equal_shape([q[..., :1, :], k[..., :1, :]])  # batch, heads, head dim
    if d2 is not None:
        chex.assert_shape(d2, (q.shape[0], q.shape[2], k.shape[2]))
    dh = q.shape[-1]
    logits = bmm(q, k, compute_dtype, transpose_b=True)  # "bhnd,bhmd->bhnm"
    logits = logits / jnp.sqrt(jnp.asarray(dh, logits.dtype))
    if mode == "none" or d2 is None:
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        return logits
    valid = jnp.ones(d2.shape[:-1], bool) if prior_valid is None else prior_valid
    if mode == "direct":
        s = jnp.where(valid[..., None], jnp.exp(-jnp.clip(d2 / sigma, 0.0, PRIOR_BIAS_MAX)), 0.0)
        return (1.0 + s[:, None]) * logits
    if mode == "probabilistic":
        bias = jnp.where(valid[..., None], jnp.clip(d2 / sigma, 0.0, PRIOR_BIAS_MAX), 0.0)
        return logits - bias[:, None]
    raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")


def attend(q: Array, k: Array, v: Array, key_mask: Array, mode: Mode = "none",
           d2: Array | None = None, prior_valid: Array | None = None,
           sigma: Array | float | None = None,
           compute_dtype: str = "float32") -> tuple[Array, Array]:
    """Masked multi-head attention with the prior.

    Args:
      q: [B, H, N, dh]; k, v: [B, H, M, dh]; key_mask: [B, M] bool (False = padding).
      mode, d2, prior_valid, sigma: see :func:`attention_logits`.
      compute_dtype: dtype of both products' inputs (the softmax is float32).

    Returns:
      messages: [B, H, N, dh] float32 = sum_j alpha_ij v_j;  alpha: [B, H, N, M] float32.
    """
    chex.assert_shape(key_mask, (k.shape[0], k.shape[2]))
    chex.assert_equal_shape([k, v])
    logits = attention_logits(q, k, mode, d2, prior_valid, sigma, compute_dtype)
    any_key = jnp.any(key_mask, -1)[:, None, None, None]
    # -inf for padding; a query without any valid key softmaxes zeros (then zeroed), so that
    # neither its value nor its gradient is NaN
    logits = jnp.where(key_mask[:, None, None, :], logits, -jnp.inf)
    alpha = jax.nn.softmax(jnp.where(any_key, logits, 0.0), axis=-1)
    alpha = jnp.where(any_key, alpha, 0.0)
    messages = bmm(alpha, v, compute_dtype)  # "bhnm,bhmd->bhnd"
    return messages, alpha


def attend_in_chunks(q: Array, k: Array, v: Array, key_mask: Array, mode: Mode = "none",
                     prior: RowPrior | None = None, sigma: Array | float | None = None,
                     compute_dtype: str = "float32", chunk: int = CHUNK_ROWS) -> Array:
    """The messages of :func:`attend` with ``d2 = prior.d2()``, computed `chunk` query rows at
    a time (``lax.map``), each chunk's d2 from its own rows of the prior.

    Args:
      q: [B, H, N, dh] with N a multiple of `chunk`; k, v: [B, H, M, dh]; key_mask: [B, M].
      mode, sigma, compute_dtype: as :func:`attend`.
      prior: the prior row by row (None: no prior).

    Returns:
      messages: [B, H, N, dh] float32 (the attention weights are not kept: use :func:`attend`
      to see them).
    """
    B, H, N, dh = q.shape
    if chunk < 1 or N % chunk:
        raise ValueError(f"chunk: expected a positive divisor of the {N} query rows, got {chunk}")
    n = N // chunk

    def split(x):   # [B, N, ...] -> [n, B, chunk, ...]
        return jnp.moveaxis(x.reshape(x.shape[0], n, chunk, *x.shape[2:]), 1, 0)

    qs = jnp.moveaxis(q.reshape(B, H, n, chunk, dh), 2, 0)          # [n, B, H, chunk, dh]
    if prior is None:
        def body(qc):
            return attend(qc, k, v, key_mask, mode, None, None, sigma, compute_dtype)[0]
        out = jax.lax.map(body, qs)
    else:
        valid = jnp.ones((B, N), bool) if prior.valid is None else prior.valid
        chex.assert_shape(valid, (B, N))

        def body(args):
            qc, rows, vc = args
            return attend(qc, k, v, key_mask, mode, prior.d2_of_rows(rows), vc, sigma, compute_dtype)[0]
        out = jax.lax.map(body, (qs, jax.tree.map(split, prior.rows), split(valid)))
    return jnp.moveaxis(out, 0, 2).reshape(B, H, N, dh)
