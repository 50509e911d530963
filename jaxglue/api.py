"""The public matching API: ``init``, ``match`` (one pair, NumPy in/out) and ``match_batch``.

``match`` pads both keypoint sets to a bucket size (:data:`BUCKETS`) so that calls with
different keypoint counts reuse compiled code: one compilation per (bucket_A, bucket_B) pair
and config, none on repeated calls.
"""

from __future__ import annotations

import math
import time
from functools import partial
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import checks
from jaxglue.model import (MatcherConfig, MatcherParams, PairBatch, extract_matches, forward,
                           init_variables)
from jaxglue.padding import BUCKETS, bucket_size, pad_rows, padded_sizes
from jaxglue.prior import Prior, gate_matches, no_motion_prior, pad_prior, prior_from_depth
from jaxglue.uncertainty import pose_covariance

__all__ = ["BUCKETS", "MatchResult", "bucket_size", "init", "match", "match_batch", "pad_pair"]
# Keypoints may lie this fraction of the image size outside it (undistortion can push them
# out); farther means the wrong units or swapped (x, y), and is rejected.
OUTSIDE_TOLERANCE = 0.25
# a prior's keypoints may differ from those passed to match by float rounding, no more (px)
PRIOR_KPTS_ATOL = 1e-3


class MatchResult(NamedTuple):
    """Matches of one pair (NumPy), or of a batch (leading [B], padded) from ``match_batch``.

    matches0: [N_A] int, index into B's keypoints or -1.   matches1: [N_B] likewise.
    matching_scores0: [N_A] float in [0, 1], SuperGlue's: the probability of the keypoint's mutual
      best match before the threshold (a mutual pair below it keeps its score, its match is -1),
      0 without a mutual best.   matching_scores1: [N_B].
    log_assignment: [N_A + 1, N_B + 1] (last row/column = dustbins), only when requested.
    matches: [K, 2] int (i in A, j in B) and scores: [K] (LightGlue's layout), one pair only
    (None from ``match_batch``).
    """

    matches0: np.ndarray
    matches1: np.ndarray
    matching_scores0: np.ndarray
    matching_scores1: np.ndarray
    log_assignment: np.ndarray | None = None
    matches: np.ndarray | None = None
    scores: np.ndarray | None = None


def init(config: MatcherConfig | None = None, key: jax.Array | int = 0) -> MatcherParams:
    """Fresh weights for `config` (default :class:`MatcherConfig`); `key` a PRNG key or seed."""
    config = MatcherConfig() if config is None else config
    if not isinstance(config, MatcherConfig):
        raise ValueError(f"config: expected a MatcherConfig, got {type(config).__name__}")
    if isinstance(key, int):
        key = jax.random.PRNGKey(key)
    return MatcherParams(init_variables(config, key), config)


# pairs per forward pass inside match_batch: on a CPU a whole batch's [B, N, M] attention and
# Sinkhorn arrays fall out of cache and run slower than a few pairs at a time (lax.map).
# B = 8, N = 512 (benchmarks/NOTES.md): chunks of 4 give 1.5x the throughput of single calls
# with bf16 products, 1.1-1.2x in float32; chunks of 8 (the whole batch) are slowest.
BATCH_CHUNK = 4


def _forward_chunked(params: MatcherParams, batch: PairBatch, chunk: int):
    B = batch.kpts0.shape[0]
    if B <= chunk:
        return forward(params, batch, early_stop=True)
    chunk = math.gcd(B, chunk)  # the largest chunk <= `chunk` that divides B (lax.map needs equal chunks)
    chunks = jax.tree.map(lambda x: x.reshape(B // chunk, chunk, *x.shape[1:]), batch)
    log_P = jax.lax.map(lambda b: forward(params, b, early_stop=True), chunks)
    return log_P.reshape(B, *log_P.shape[2:])


@partial(jax.jit, static_argnames=("with_log_assignment",))
def _match_padded(params: MatcherParams, batch: PairBatch, threshold, gate, with_log_assignment: bool):
    """(matches0, matches1, scores0, scores1, log_P or None, finite [B]): `finite` says that
    every real entry of each pair's log assignment is finite (checked by the callers).
    `threshold` and `gate` (the prior gate, 0 = off) are traced: a new value does not recompile."""
    log_P = _forward_chunked(params, batch, BATCH_CHUNK)
    m0, m1, s0, s1 = extract_matches(log_P, batch.mask0, batch.mask1, threshold)
    if batch.prior is not None:
        # a gated pair keeps its probability in the scores, as a pair below the threshold does
        m0, m1 = gate_matches(batch.prior, m0, m1, gate)
    row_ok = jnp.concatenate([batch.mask0, jnp.ones_like(batch.mask0[:, :1])], 1)
    col_ok = jnp.concatenate([batch.mask1, jnp.ones_like(batch.mask1[:, :1])], 1)
    ok = row_ok[:, :, None] & col_ok[:, None, :]
    finite = jnp.all(jnp.where(ok, jnp.isfinite(log_P), True), (1, 2))
    return m0, m1, s0, s1, (log_P if with_log_assignment else None), finite


def _raise_if_not_finite(finite, batch: PairBatch, where: str) -> None:
    """A NaN inside the model is an error naming the likely input, never "no matches"."""
    finite = np.asarray(finite)
    if finite.all():
        return
    b = int(np.argmin(finite))
    m0, m1 = np.asarray(batch.mask0[b], bool), np.asarray(batch.mask1[b], bool)
    desc = max(float(np.abs(np.asarray(batch.desc0[b])[m0]).max(initial=0)),
               float(np.abs(np.asarray(batch.desc1[b])[m1]).max(initial=0)))
    clues = [f"max |descriptor| = {desc:.2g}" + (" (far beyond any descriptor's range: the products overflow "
                                                  "float32; normalise them)" if desc > 1e6 else "")]
    if batch.prior is not None:
        pr = jax.tree.map(lambda x: np.asarray(x)[b], batch.prior)
        vA = m0 & np.asarray(pr.valid_A, bool)
        vB = m1 & np.asarray(pr.valid_B, bool)
        d2 = np.concatenate([np.asarray(pr.d2_AB)[vA][:, m1].ravel(), np.asarray(pr.d2_BA)[vB][:, m0].ravel()])
        if d2.size:
            clues.append(f"prior d2 in [{d2.min():.3g}, {d2.max():.3g}]")
    raise ValueError(f"{where}: the model's log assignment is not finite (NaN/inf) for these inputs; "
                     f"{'; '.join(clues)}. Check desc, kpts, image_size and prior; nothing was matched")


def match_batch(params: MatcherParams, batch, return_log_assignment: bool = False, *,
                threshold: float | None = None, pad_to: int | None = None, prior_gate: float | None = None):
    """Match several pairs in one compiled call.

    Args:
      batch: either a list of pairs, each a dict of :func:`match`'s arguments (``kpts``,
        ``desc``, ``image_size``, optional ``prior`` and ``scores``), or a padded
        :class:`~jaxglue.model.PairBatch` (leading [B]; the data loaders build these).
      return_log_assignment: also return the log assignment.
      threshold: on the matching probability (default: the model's ``match_threshold``).
      prior_gate: as in :func:`match` (default: the model's ``prior_gate``).
      pad_to: for a list, pad every pair's images to this many keypoints (as in
        :func:`match`: one compiled shape per batch size, whatever the counts).

    Returns:
      For a list: a list of :class:`MatchResult` of NumPy arrays, each exactly what
      :func:`match` returns for that pair (all pairs are padded to the largest buckets among
      them and run together). For a PairBatch: one :class:`MatchResult` of JAX arrays with
      the leading batch dim; padded entries of matches are -1 and their scores 0.
    """
    if not isinstance(batch, PairBatch):
        return _match_list(params, batch, return_log_assignment, threshold, pad_to, prior_gate)
    if pad_to is not None:
        raise ValueError("pad_to: only for a list of pairs; a PairBatch is padded already (its N and M)")
    _check_params(params)
    threshold, gate = _threshold(params, threshold), _gate(params, prior_gate)
    B = checks.check_shape("batch.kpts0", batch.kpts0, ("B", "N", 2))
    checks.check_shape("batch.kpts1", batch.kpts1, ("B", "M", 2), B)
    checks.check_shape("batch.desc0", batch.desc0, ("B", "N", params.config.descriptor_dim), B)
    checks.check_shape("batch.desc1", batch.desc1, ("B", "M", params.config.descriptor_dim), B)
    for name in ("scores0", "mask0"):
        checks.check_shape(f"batch.{name}", getattr(batch, name), ("B", "N"), B)
    for name in ("scores1", "mask1"):
        checks.check_shape(f"batch.{name}", getattr(batch, name), ("B", "M"), B)
    checks.check_shape("batch.size0", batch.size0, ("B", 2), B)
    checks.check_shape("batch.size1", batch.size1, ("B", 2), B)
    if batch.prior is not None:
        _check_prior_shapes(batch.prior, B, "batch.prior.")
    _check_batch_values(batch)
    *out, finite = _match_padded(params, batch, threshold, gate, return_log_assignment)
    _raise_if_not_finite(finite, batch, "match_batch")
    return MatchResult(*out)


_PAIR_KEYS = ("kpts", "desc", "prior", "image_size", "scores")


def _match_list(params: MatcherParams, pairs, return_log_assignment: bool, threshold,
                pad_to: int | None = None, prior_gate: float | None = None) -> list[MatchResult]:
    _check_params(params)
    gate = _gate(params, prior_gate)
    if isinstance(pairs, (str, bytes, dict)) or not isinstance(pairs, Sequence):
        raise ValueError(f"batch: expected a list of pairs (dicts of match's arguments) or a PairBatch, got "
                         f"{type(pairs).__name__}")
    padded, results = [], [None] * len(pairs)
    for k, pair in enumerate(pairs):
        if not isinstance(pair, dict) or set(pair) - set(_PAIR_KEYS) or not {"kpts", "desc"} <= set(pair):
            raise ValueError(f"batch[{k}]: expected a dict with kpts, desc, image_size and optionally prior, scores "
                             f"(match's arguments), got {pair if not isinstance(pair, dict) else sorted(pair)!r}")
        try:
            b, counts = pad_pair(params, pair["kpts"], pair["desc"], pair.get("prior"),
                                 image_size=pair.get("image_size"), scores=pair.get("scores"), pad_to=pad_to)
        except ValueError as e:
            raise ValueError(f"batch[{k}]: {e}") from None
        if b is None:  # 0 keypoints on a side: match's answer without the model
            results[k] = match(params, pair["kpts"], pair["desc"], pair.get("prior"), image_size=pair.get("image_size"),
                               scores=pair.get("scores"), threshold=threshold,
                               return_log_assignment=return_log_assignment, prior_gate=prior_gate)
        else:
            padded.append((k, b, counts))
    if padded:
        NA = max(b.kpts0.shape[1] for _, b, _ in padded)
        NB = max(b.kpts1.shape[1] for _, b, _ in padded)
        # a line-metric (epipolar) prior next to point priors: the others get identity metrics
        metric = any(b.prior is not None and b.prior.metric_AB is not None for _, b, _ in padded)
        batch = jax.tree.map(lambda *x: np.concatenate(x), *[_repad(b, NA, NB, metric) for _, b, _ in padded])
        m0, m1, s0, s1, log_P, finite = _match_padded(params, batch, _threshold(params, threshold), gate,
                                                      return_log_assignment)
        _raise_if_not_finite(finite, batch, "match_batch")
        m0, m1, s0, s1 = (np.asarray(x) for x in (m0, m1, s0, s1))
        log_P = None if log_P is None else np.asarray(log_P)
        for r, (k, _, (nA, nB)) in enumerate(padded):
            results[k] = _crop_result(m0[r], m1[r], s0[r], s1[r], None if log_P is None else log_P[r], nA, nB)
    return results


def _repad(batch: PairBatch, NA: int, NB: int, metric: bool = False) -> PairBatch:
    """A [1, ...] padded pair padded further to NA / NB keypoints (padding stays padding);
    `metric`: see :func:`~jaxglue.prior.pad_prior`."""
    one = jax.tree.map(lambda x: np.asarray(x)[0], batch)
    sides = dict(kpts0=NA, kpts1=NB, desc0=NA, desc1=NB, scores0=NA, scores1=NB, mask0=NA, mask1=NB)
    pr = None if one.prior is None else pad_prior(one.prior, NA, NB, with_metric=metric)
    padded = PairBatch(**{k: pad_rows(getattr(one, k), n) for k, n in sides.items()},
                       size0=one.size0, size1=one.size1, prior=pr)
    return jax.tree.map(lambda x: x[None], padded)


def _check_batch_values(batch: PairBatch) -> None:
    """The value checks of :func:`match` for a padded batch (concrete arrays only)."""
    for name in ("kpts0", "kpts1", "desc0", "desc1", "scores0", "scores1", "size0", "size1"):
        x = getattr(batch, name)
        _check_real(f"batch.{name}", x)
        checks.check_finite(f"batch.{name}", x)
    for name in ("mask0", "mask1"):
        x = getattr(batch, name)
        if checks.is_concrete(x) and np.asarray(x).dtype != bool:
            raise ValueError(f"batch.{name}: expected a bool mask (True = real keypoint), got dtype "
                             f"{np.asarray(x).dtype}")
    for name in ("size0", "size1"):
        x = getattr(batch, name)
        if checks.is_concrete(x) and np.any(np.asarray(x) < 1):
            raise ValueError(f"batch.{name}: image sizes (H, W) must be >= 1 pixel, got {np.asarray(x).tolist()}")
    if batch.prior is not None:
        _check_prior_values(batch.prior, "batch.prior.")
        _check_batch_prior_fits(batch)


def _moved_keypoints(mine: np.ndarray, given) -> np.ndarray:
    """[..., N] bool: keypoints of a prior (`mine` [..., N, 2]) more than PRIOR_KPTS_ATOL px
    from the ones given to match."""
    if mine.shape[-2] == 0:
        return np.zeros(mine.shape[:-1], bool)
    return np.abs(mine - np.asarray(given, np.float32)).max(-1) > PRIOR_KPTS_ATOL


def _check_batch_prior_fits(batch: PairBatch) -> None:
    """Each pair's prior was built for that pair's keypoints (real rows) and image sizes: the
    model reads the predictions against the batch's keypoints, so a prior of other keypoints
    would be silently wrong (concrete arrays only)."""
    pr = batch.prior
    arrays = (pr.kpts_A, pr.kpts_B, pr.size_A, pr.size_B, batch.kpts0, batch.kpts1, batch.mask0, batch.mask1)
    if not all(checks.is_concrete(x) for x in arrays):
        return
    for side, k, mine, given, mask in (("A", 0, pr.kpts_A, batch.kpts0, batch.mask0),
                                       ("B", 1, pr.kpts_B, batch.kpts1, batch.mask1)):
        mine, given, mask = np.asarray(mine, np.float32), np.asarray(given, np.float32), np.asarray(mask, bool)
        if mine.shape != given.shape:
            raise ValueError(f"batch.prior.kpts_{side}: shape {mine.shape} does not match batch.kpts{k} {given.shape}")
        bad = _moved_keypoints(mine, given) & mask
        if bad.any():
            b, i = map(int, np.argwhere(bad)[0])
            raise ValueError(f"batch.prior: pair {b} was built for other keypoints than batch.kpts{k} (keypoint {i} is "
                             f"({mine[b, i, 0]:.2f}, {mine[b, i, 1]:.2f}) in prior.kpts_{side} but "
                             f"({given[b, i, 0]:.2f}, {given[b, i, 1]:.2f}) in the batch)")
    for side, k, mine, given in (("A", 0, pr.size_A, batch.size0), ("B", 1, pr.size_B, batch.size1)):
        mine, given = np.asarray(mine, np.float64), np.asarray(given, np.float64)
        if mine.shape != given.shape or not np.allclose(mine, given):
            raise ValueError(f"batch.prior.size_{side}: built for image sizes {mine.tolist()} but batch.size{k} "
                             f"is {given.tolist()}")


def _check_real(name: str, x) -> None:
    """Real numbers only: strings, objects and complex values get an error naming `name`."""
    dtype = np.dtype(x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype)
    if dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected real numbers (float or int), got dtype {dtype}")


def _as_real(name: str, x) -> np.ndarray:
    a = np.asarray(x)
    _check_real(name, a)
    return a.astype(np.float32)


def _check_prior_values(prior: Prior, prefix: str) -> None:
    for f in ("kpts_A", "kpts_B", "pred_AB", "pred_BA", "size_A", "size_B", "metric_AB", "metric_BA"):
        x = getattr(prior, f)
        if x is not None:
            _check_real(prefix + f, x)
            checks.check_finite(prefix + f, x)
    for f in ("valid_A", "valid_B"):
        x = getattr(prior, f)
        if checks.is_concrete(x) and np.asarray(x).dtype != bool:
            raise ValueError(f"{prefix}{f}: expected a bool array (True = the row has a prediction), got dtype "
                             f"{np.asarray(x).dtype}")


def _check_params(params) -> None:
    if not isinstance(params, MatcherParams):
        raise ValueError(f"params: expected MatcherParams from jaxglue.init/jaxglue.load, "
                         f"got {type(params).__name__}")


def _check_prior_shapes(prior: Prior, dims: dict, prefix: str) -> None:
    lead = ("B",) if "B" in dims else ()
    if not isinstance(prior, Prior):
        raise ValueError(f"{prefix.rstrip('.')}: expected a jaxglue.Prior (from a prior_from_* builder) or None, "
                         f"got {type(prior).__name__}")
    for f, key in (("kpts_A", "N"), ("pred_AB", "N"), ("kpts_B", "M"), ("pred_BA", "M")):
        checks.check_shape(prefix + f, getattr(prior, f), (*lead, key, 2), dims)
    checks.check_shape(prefix + "valid_A", prior.valid_A, (*lead, "N"), dims)
    checks.check_shape(prefix + "valid_B", prior.valid_B, (*lead, "M"), dims)
    checks.check_shape(prefix + "size_A", prior.size_A, (*lead, 2), dims)
    checks.check_shape(prefix + "size_B", prior.size_B, (*lead, 2), dims)
    for f, key in (("metric_AB", "N"), ("metric_BA", "M")):
        if getattr(prior, f) is not None:
            checks.check_shape(prefix + f, getattr(prior, f), (*lead, key, 2, 2), dims)


def _check_prior_fits(prior: Prior, kA: np.ndarray, kB: np.ndarray, size_A, size_B) -> None:
    """The prior was built for these keypoints and image sizes (its distances derive from them)."""
    for side, mine, given in (("A", prior.kpts_A, kA), ("B", prior.kpts_B, kB)):
        mine = np.asarray(mine, np.float32)
        moved = _moved_keypoints(mine, given)
        if moved.any():
            i = int(np.argmax(moved))  # the first that differs
            raise ValueError(f"prior: built for other keypoints than kpts[{'AB'.index(side)}] (keypoint {i} is "
                             f"({mine[i, 0]:.2f}, {mine[i, 1]:.2f}) in prior.kpts_{side} but "
                             f"({given[i, 0]:.2f}, {given[i, 1]:.2f}) here); "
                             f"build the prior from the keypoints you match, in the same order")
    for side, mine, given in (("A", prior.size_A, size_A), ("B", prior.size_B, size_B)):
        if not np.allclose(np.asarray(mine, np.float64), given):
            raise ValueError(f"prior: built for image size (H, W) = {tuple(np.asarray(mine).tolist())} of {side} but "
                             f"image_size gives {tuple(given)}; its distances are normalised by the image size")


def _pair(name: str, x) -> tuple:
    if not (isinstance(x, (tuple, list)) and len(x) == 2):
        raise ValueError(f"{name}: expected a pair (for image A, for image B), got {type(x).__name__}")
    return tuple(x)


def _image_sizes(image_size) -> tuple[tuple[int, int], tuple[int, int]]:
    if image_size is None:
        raise ValueError("image_size: required, (H, W) for both images or ((H_A, W_A), (H_B, W_B)); "
                         "keypoints are normalised by it")
    try:
        arr = np.asarray(image_size, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape == (2,):
        arr = np.stack([arr, arr])
    if (arr.shape != (2, 2) or not np.all(np.isfinite(arr)) or np.any(arr < 1)
            or np.any(arr != np.round(arr))):
        raise ValueError(f"image_size: expected (H, W) or ((H_A, W_A), (H_B, W_B)) of whole pixel "
                         f"counts >= 1, got {image_size!r}")
    return (int(arr[0, 0]), int(arr[0, 1])), (int(arr[1, 0]), int(arr[1, 1]))


def _check_inside(name: str, kpts: np.ndarray, size: tuple[int, int]) -> None:
    if len(kpts) == 0:
        return
    H, W = size
    lo = -0.5 - OUTSIDE_TOLERANCE * np.array([W, H])
    hi = np.array([W, H]) - 0.5 + OUTSIDE_TOLERANCE * np.array([W, H])
    bad = np.any((kpts < lo) | (kpts > hi), 1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{name}: keypoint {i} at {tuple(kpts[i])} lies far outside the "
                         f"{W}x{H} image (given as image_size (H, W) = {size}); keypoints are "
                         f"(x, y) pixels")


def match(params: MatcherParams, kpts: Sequence[np.ndarray], desc: Sequence[np.ndarray],
          prior: Prior | None = None, *, image_size=None, scores: Sequence[np.ndarray] | None = None,
          threshold: float | None = None, return_log_assignment: bool = False,
          pad_to: int | None = None, prior_gate: float | None = None) -> MatchResult:
    """Match the keypoints of two images.

    Args:
      params: from :func:`jaxglue.init` or :func:`jaxglue.load` (carries its config).
      kpts: (kpts_A [N_A, 2], kpts_B [N_B, 2]) in pixels (x, y), pixel centres at integers.
      desc: (desc_A [N_A, C], desc_B [N_B, C]) with C = params.config.descriptor_dim.
      prior: a :class:`~jaxglue.prior.Prior` for this pair (e.g. ``prior_from_depth``), or
        None for no motion estimate: a prior-trained model then keeps its self prior (computed
        from the keypoints) and runs its cross steps without spatial information; a model with
        ``attention="none"`` refuses a prior.
      image_size: keyword, (H, W) of both images, or ((H_A, W_A), (H_B, W_B)): keypoints are
        normalised by it and checked to lie (nearly) inside the image.
      scores: (scores_A [N_A], scores_B [N_B]) detection scores. Required by models with
        ``config.keypoint_scores == "detector"``; unused by "ignored" models (the default),
        whose encoder sees 1 for every keypoint in training and here alike.
      threshold: keep mutual best matches whose probability exceeds it (default: the model's
        ``match_threshold``); a call argument, so sweeping it does not recompile.
      prior_gate: with a prior, drop the matches it rules out: a squared distance m2 to the
        prediction above this in either direction (:func:`jaxglue.prior.gate_matches`; a
        squared Mahalanobis distance when the prior states its covariance, e.g. 9.21 = the
        99 % chi-square gate for 2 degrees of freedom, else in units of 2 % of the image
        side); 0 = off; default: the model's ``prior_gate``. Ignored without a prior; a call
        argument like ``threshold`` (no recompile).
      return_log_assignment: also return the [N_A + 1, N_B + 1] log assignment.
      pad_to: pad both images to this many keypoints instead of their buckets (>= both
        counts): one compiled shape, so a front end whose frames have anywhere from a few to
        `pad_to` keypoints never compiles mid-sequence and every call costs the same (that of
        `pad_to`). The matches do not depend on it (padding is masked).

    Returns:
      :class:`MatchResult` of NumPy arrays. With 0 keypoints on either side every keypoint is
      unmatched (-1) and nothing is compiled.

    Raises:
      ValueError naming the argument for mismatched counts, a wrong descriptor size, NaN/inf,
      keypoints far outside the image, or a prior of the wrong shape.
    """
    batch, (nA, nB) = pad_pair(params, kpts, desc, prior, image_size=image_size, scores=scores, pad_to=pad_to)
    threshold, gate = _threshold(params, threshold), _gate(params, prior_gate)
    if batch is None:
        log_P = None
        if return_log_assignment:  # everything in the dustbins
            log_P = np.full((nA + 1, nB + 1), -np.inf, np.float32)
            log_P[:nA, nB] = 0.0
            log_P[nA, :nB] = 0.0
        return MatchResult(np.full(nA, -1, np.int32), np.full(nB, -1, np.int32),
                           np.zeros(nA, np.float32), np.zeros(nB, np.float32), log_P,
                           np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
    m0, m1, s0, s1, log_P, finite = _match_padded(params, batch, threshold, gate, return_log_assignment)
    _raise_if_not_finite(finite, batch, "match")
    return _crop_result(*(np.asarray(x)[0] for x in (m0, m1, s0, s1)),
                        None if log_P is None else np.asarray(log_P)[0], nA, nB)


WARMUP_PRIORS = (None, "point", "covariance")


def warmup(params: MatcherParams, counts: Sequence[int] = (512,), *, image_size=(480, 640),
           prior: str | None = "point", pad_to: int | None = None,
           depth_mode: str = "bilinear") -> dict[tuple[int, int], float]:
    """Compile :func:`match` ahead of time for every pair of keypoint buckets that `counts`
    fall into, so that a SLAM front end does not stall mid-sequence when a frame's keypoint
    count first reaches a new bucket (each compile takes seconds on a CPU).

    Args:
      params: the model that will be called.
      counts: keypoint counts to expect in either image (e.g. ``range(32, 513, 32)``); each
        maps to its bucket (:data:`BUCKETS`), and every (bucket_A, bucket_B) pair is compiled.
      image_size: keyword, (H, W) of the camera images.
      prior: the kind of prior the calls will pass, since each compiles separately: None,
        "point" (``prior_from_depth`` without ``pose_cov``) or "covariance" (with it).
      pad_to: the calls will pass ``pad_to`` (to :func:`match` and the prior builder): then
        the one (pad_to, pad_to) shape is compiled, and every count must be <= pad_to.
      depth_mode: the ``prior_from_depth`` depth sampling the calls will use (it is compiled
        into the prior builder).
    Returns:
      {(bucket_A, bucket_B): seconds of that first call} (compile + one match).
    """
    if prior not in WARMUP_PRIORS:
        raise ValueError(f"prior: expected one of {WARMUP_PRIORS}, got {prior!r}")
    counts = list(counts)
    if not counts or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1 for n in counts):
        raise ValueError(f"counts: expected keypoint counts >= 1, got {counts!r}")
    if pad_to is not None:
        padded_sizes(max(counts), max(counts), pad_to)   # raises on a pad_to below a count
    H, W = _pair("image_size", image_size)
    cfg = params.config
    rng = np.random.default_rng(0)
    K = np.array([[W, 0.0, (W - 1) / 2], [0.0, W, (H - 1) / 2], [0.0, 0.0, 1.0]], np.float32)
    depth = np.full((H, W), 2.0, np.float32)
    buckets = [int(pad_to)] if pad_to is not None else sorted({bucket_size(int(n)) for n in counts})
    times = {}
    for nA in buckets:
        for nB in buckets:
            kpts = [rng.uniform([0, 0], [W - 1, H - 1], (n, 2)).astype(np.float32) for n in (nA, nB)]
            desc = [rng.normal(size=(n, cfg.descriptor_dim)).astype(np.float32) for n in (nA, nB)]
            scores = ([np.ones(n, np.float32) for n in (nA, nB)]
                      if cfg.keypoint_encoder and cfg.keypoint_scores == "detector" else None)
            pr = None
            if prior is not None:
                pr = prior_from_depth(kpts[0], kpts[1], depth, depth, K, K, np.eye(4, dtype=np.float32),
                                      size_A=(H, W), size_B=(H, W), depth_mode=depth_mode, pad_to=pad_to,
                                      pose_cov=pose_covariance(1.0, 0.01) if prior == "covariance" else None)
            t0 = time.perf_counter()
            match(params, kpts, desc, pr, image_size=(H, W), scores=scores, pad_to=pad_to)
            times[(nA, nB)] = time.perf_counter() - t0
    return times


def _crop_result(m0, m1, s0, s1, lp, nA: int, nB: int) -> MatchResult:
    """One padded pair's outputs (NumPy) cropped to its N_A / N_B keypoints."""
    log_P = None
    if lp is not None:
        log_P = np.concatenate([np.concatenate([lp[:nA, :nB], lp[:nA, -1:]], 1),
                                np.concatenate([lp[-1:, :nB], lp[-1:, -1:]], 1)], 0)
    m0, s0 = m0[:nA], s0[:nA]
    i = np.flatnonzero(m0 >= 0)
    return MatchResult(m0, m1[:nB], s0, s1[:nB], log_P, np.stack([i, m0[i]], 1).astype(np.int32), s0[i])


def _threshold(params: MatcherParams, threshold) -> np.ndarray:
    t = params.config.match_threshold if threshold is None else threshold
    if not (isinstance(t, (int, float, np.floating, np.integer)) and not isinstance(t, bool) and 0.0 <= t < 1.0):
        raise ValueError(f"threshold: expected a number in [0, 1) (a matching probability), got {t!r}")
    return np.float32(t)


def _gate(params: MatcherParams, prior_gate) -> np.ndarray:
    g = params.config.prior_gate if prior_gate is None else prior_gate
    ok = isinstance(g, (int, float, np.floating, np.integer)) and not isinstance(g, bool)
    if not (ok and math.isfinite(g) and g >= 0):
        raise ValueError(f"prior_gate: expected a finite number >= 0 (a squared Mahalanobis distance, "
                         f"e.g. 9.21; 0 = off), got {g!r}")
    return np.float32(g)


def pad_pair(params: MatcherParams, kpts, desc, prior: Prior | None = None, *, image_size=None,
             scores=None, pad_to: int | None = None,
             with_metric: bool = False) -> tuple[PairBatch | None, tuple[int, int]]:
    """Check one pair's inputs (as :func:`match`) and pad them to their buckets.

    Returns (a [1, ...] :class:`PairBatch`, (N_A, N_B)); the batch is None when either image
    has no keypoints. ``match`` is ``_match_padded`` on this batch, cropped to (N_A, N_B).
    `pad_to`: pad both images to this many rows instead (an exported bucket); `with_metric`:
    a point prior gets identity metric rows (the exported program's inputs).
    """
    _check_params(params)
    cfg = params.config
    kA, kB = (_as_real(f"kpts[{i}]", k) for i, k in enumerate(_pair("kpts", kpts)))
    dA, dB = (_as_real(f"desc[{i}]", d) for i, d in enumerate(_pair("desc", desc)))
    dims = checks.check_shape("kpts[0]", kA, ("N_A", 2))
    checks.check_shape("kpts[1]", kB, ("N_B", 2), dims)
    checks.check_shape("desc[0]", dA, ("N_A", None), dims)
    checks.check_shape("desc[1]", dB, ("N_B", None), dims)
    for name, d in (("desc[0]", dA), ("desc[1]", dB)):
        if d.shape[1] != cfg.descriptor_dim:
            raise ValueError(f"{name}: descriptors have {d.shape[1]} dims but the model expects "
                             f"descriptor_dim={cfg.descriptor_dim}")
    for name, x in (("kpts[0]", kA), ("kpts[1]", kB), ("desc[0]", dA), ("desc[1]", dB)):
        checks.check_finite(name, x)
    size_A, size_B = _image_sizes(image_size)
    _check_inside("kpts[0]", kA, size_A)
    _check_inside("kpts[1]", kB, size_B)
    if scores is None:
        if cfg.keypoint_encoder and cfg.keypoint_scores == "detector":
            raise ValueError("scores: this model was trained with detector scores (MatcherConfig.keypoint_scores="
                             "'detector'); pass scores=(scores_A, scores_B) normalised as in training "
                             "(jaxglue.features: response / max response of the image)")
        sA, sB = np.ones(len(kA), np.float32), np.ones(len(kB), np.float32)
    else:
        sA, sB = (_as_real(f"scores[{i}]", x) for i, x in enumerate(_pair("scores", scores)))
        checks.check_shape("scores[0]", sA, ("N_A",), dims)
        checks.check_shape("scores[1]", sB, ("N_B",), dims)
        checks.check_finite("scores[0]", sA)
        checks.check_finite("scores[1]", sB)
    if prior is not None:
        if not cfg.uses_prior:
            raise ValueError("prior: this model was built with attention='none' and would ignore "
                             "the prior; pass prior=None")
        _check_prior_shapes(prior, {"N": dims["N_A"], "M": dims["N_B"]}, "prior.")
        _check_prior_values(prior, "prior.")
        _check_prior_fits(prior, kA, kB, size_A, size_B)

    nA, nB = len(kA), len(kB)
    if nA == 0 or nB == 0:
        return None, (nA, nB)
    NA, NB = padded_sizes(nA, nB, pad_to)
    if prior is None and cfg.uses_prior:
        prior = no_motion_prior(kA, kB, size_A, size_B)
    pr = None if prior is None else jax.tree.map(lambda x: x[None], pad_prior(prior, NA, NB, with_metric))
    batch = PairBatch(
        pad_rows(kA, NA)[None], pad_rows(kB, NB)[None], pad_rows(dA, NA)[None], pad_rows(dB, NB)[None],
        pad_rows(sA, NA)[None], pad_rows(sB, NB)[None],
        (np.arange(NA) < nA)[None], (np.arange(NB) < nB)[None],
        np.array([size_A], np.float32), np.array([size_B], np.float32), pr)
    return batch, (nA, nB)

