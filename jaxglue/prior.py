"""The spatial distribution prior: where each keypoint is expected to be in the other image.

A motion estimate (IMU/odometry pose ``T_AB`` with depth, a homography, or a pose without
depth) predicts, for keypoint i of A, a location in B. A :class:`Prior` carries those
predictions (and the keypoints and image sizes they were made for); the matcher derives the
squared distances d2[i, j] between prediction i and keypoint j of B inside its compiled
forward pass, and attention adds ``-d2 / sigma`` to its logits. All distances are taken in
coordinates normalised by the image size, x = u / W, y = v / H, so sigma is in normalised
units (the paper's 0.1).

Decisions the paper leaves open:

* A keypoint without a usable prediction (invalid depth, warp behind the camera, a degenerate
  epipolar line) gets an *uninformative* row: all zeros, i.e. no bias, so softmax over j is
  the plain attention. ``Prior.valid_A`` / ``valid_B`` record which rows are informative.
* Self prior: d2 between keypoints of the same image (same normalisation). It needs nothing
  but the keypoints, so the model computes it itself; :attr:`Prior.d2_AA` shows it.
* Depth-free prior (monocular VIO, beyond the paper): d2 is the squared distance of keypoint j
  of B to the epipolar line of keypoint i of A under T_AB, expressed as a per-row metric (see
  :class:`Prior`). For a (near) zero baseline the epipolar geometry degenerates; the
  prediction then is the rotation-only homography ``K_B R K_A^-1``, exact for a pure rotation.

Every builder takes (kpts_A, kpts_B, <motion model>, ..., size_A, size_B) with sizes (H, W);
checks run on the host, the warp itself is compiled once per keypoint bucket
(:data:`jaxglue.padding.BUCKETS`), so a SLAM loop with a varying keypoint count does not
recompile.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import checks, uncertainty
from jaxglue.geometry import (fundamental_matrix, sample_depth, se3_inverse,
                              warp_points_homography, warp_points_with_depth)
from jaxglue.padding import pad_rows, padded_sizes

Array = jax.Array


class Prior(NamedTuple):
    """A motion estimate's predictions for one pair (a pytree of arrays; a batch of pairs
    carries a leading [B] on every field).

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] the keypoints (pixels) the prior was built for;
      ``jaxglue.match`` refuses a prior built for other keypoints.
    pred_AB: [N_A, 2] where A's keypoint i is expected in B (pixels; 0 where not valid_A).
    valid_A: [N_A] bool, rows with a prediction; the others are uninformative.
    pred_BA: [N_B, 2], valid_B: [N_B] the same for B's keypoints predicted in A.
    size_A, size_B: [2] (H, W) of the images, which normalise every distance.
    metric_AB: None (a point prediction: d2 is the squared distance to pred_AB) or
      [N_A, 2, 2] matrices M_i with d2_ij = |M_i (x_j - p_i)|^2 in normalised coordinates:
      M_i = [[n_x, n_y], [0, 0]] is the squared distance to the line through p_i with unit
      normal n (the epipolar prior); the identity is a point prediction again.
    metric_BA: None or [N_B, 2, 2], likewise.
    """

    kpts_A: Array
    kpts_B: Array
    pred_AB: Array
    valid_A: Array
    pred_BA: Array
    valid_B: Array
    size_A: Array
    size_B: Array
    metric_AB: Array | None = None
    metric_BA: Array | None = None

    @property
    def d2_AB(self) -> Array:
        """[..., N_A, N_B] squared normalised distance of A's predictions to B's keypoints."""
        return cross_sqdist(self.pred_AB, self.valid_A, self.kpts_B, self.size_B, self.metric_AB)

    @property
    def d2_BA(self) -> Array:
        """[..., N_B, N_A] the same for B's predictions in A."""
        return cross_sqdist(self.pred_BA, self.valid_B, self.kpts_A, self.size_A, self.metric_BA)

    @property
    def d2_AA(self) -> Array:
        """[..., N_A, N_A] self prior of A (what the model computes from the keypoints)."""
        return self_sqdist(self.kpts_A, self.size_A)

    @property
    def d2_BB(self) -> Array:
        """[..., N_B, N_B] self prior of B."""
        return self_sqdist(self.kpts_B, self.size_B)

    def swapped(self) -> "Prior":
        """The prior of the pair (B, A)."""
        return Prior(self.kpts_B, self.kpts_A, self.pred_BA, self.valid_B, self.pred_AB, self.valid_A,
                     self.size_B, self.size_A, self.metric_BA, self.metric_AB)

    def without_predictions(self) -> "Prior":
        """The same pair with no informative row: the model then runs its cross steps as plain
        attention, exactly as with ``prior=None`` (training uses it to teach prior-less
        matching; the self prior, which needs only the keypoints, stays)."""
        return self._replace(pred_AB=jnp.zeros_like(self.pred_AB), valid_A=jnp.zeros_like(self.valid_A, bool),
                             pred_BA=jnp.zeros_like(self.pred_BA), valid_B=jnp.zeros_like(self.valid_B, bool))

    def numpy(self) -> "Prior":
        """The same prior with NumPy arrays (for stacking, padding, saving)."""
        return jax.tree.map(np.asarray, self)


def _size_wh(size, dtype) -> Array:
    """(H, W) [..., 2] -> [..., 1, 2] as (W, H), to divide [..., N, 2] pixels by."""
    return jnp.asarray(size, dtype)[..., None, ::-1]


def _check_size(name: str, size) -> None:
    checks.check_shape(name, size, (2,))
    if checks.is_concrete(size):
        s = np.asarray(size, np.float64)
        if not (np.all(np.isfinite(s)) and np.all(s > 0)):
            raise ValueError(f"{name}: image size (H, W) must be two positive numbers, got {tuple(s)}")


def normalize_keypoints(kpts: Array, size) -> Array:
    """Pixels [..., N, 2] -> normalised (u / W, v / H) for images of size (H, W) [..., 2]."""
    kpts = jnp.asarray(kpts)
    return kpts / _size_wh(size, kpts.dtype)


def sqdist(x: Array, y: Array) -> Array:
    """Pairwise squared Euclidean distances.  x: [..., N, 2], y: [..., M, 2] -> [..., N, M].

    Computed from differences (not |x|^2 + |y|^2 - 2xy), so it is exact at 0 and never negative;
    one coordinate at a time, because XLA:CPU runs a sum over a trailing axis of 2 as a scalar
    loop (the [N, M, 2] form took 74 ms at N = M = 2048 here, this one 1.9 ms).
    """
    dx = x[..., :, None, 0] - y[..., None, :, 0]
    dy = x[..., :, None, 1] - y[..., None, :, 1]
    return dx * dx + dy * dy


def cross_sqdist(kpts_pred: Array, valid: Array, kpts_other: Array, size_other,
                 metric: Array | None = None) -> Array:
    """Cross prior from predicted positions.

    Args:
      kpts_pred: [..., N, 2] predicted pixel positions in the other image.
      valid: [..., N] bool, False rows become uninformative (all zeros).
      kpts_other: [..., M, 2] the other image's keypoints (pixels).
      size_other: (H, W) [..., 2] of the other image.
      metric: None or [..., N, 2, 2], see :class:`Prior`.

    Returns:
      d2: [..., N, M] in normalised units.
    """
    kpts_pred, kpts_other, valid = jnp.asarray(kpts_pred), jnp.asarray(kpts_other), jnp.asarray(valid)
    chex.assert_axis_dimension(kpts_pred, -1, 2)
    chex.assert_axis_dimension(kpts_other, -1, 2)
    chex.assert_shape(valid, kpts_pred.shape[:-1])
    if metric is not None:
        chex.assert_shape(metric, (*kpts_pred.shape, 2))
    x_pred = normalize_keypoints(kpts_pred, size_other)
    x_other = normalize_keypoints(kpts_other, size_other)
    if metric is None:
        d2 = sqdist(x_pred, x_other)
    else:
        # per coordinate, as in sqdist: |M d|^2 with d = x_j - p_i, rows i of M [..., N, 2, 2]
        Mt = jnp.asarray(metric, x_pred.dtype)[..., :, None, :, :]      # [..., N, 1, 2, 2]
        dx = x_other[..., None, :, 0] - x_pred[..., :, None, 0]          # [..., N, M]
        dy = x_other[..., None, :, 1] - x_pred[..., :, None, 1]
        e0 = Mt[..., 0, 0] * dx + Mt[..., 0, 1] * dy
        e1 = Mt[..., 1, 0] * dx + Mt[..., 1, 1] * dy
        d2 = e0 * e0 + e1 * e1
    return jnp.where(valid.astype(bool)[..., :, None], d2, 0.0)


def self_sqdist(kpts: Array, size) -> Array:
    """Self prior: [..., N, 2] pixels, size (H, W) [..., 2] -> [..., N, N] squared normalised
    distances."""
    x = normalize_keypoints(kpts, size)
    return sqdist(x, x)


def assignment_log_prior(d2_AB: Array, valid_A: Array, d2_BA: Array, valid_B: Array,
                         weight: Array | float, dof: Array | float) -> Array:
    """The prior's log-likelihood term for the assignment scores (added before Sinkhorn).

    Attention alone lets the model read the prior as a hint; this term lets a precise prior
    decide between keypoints whose descriptors are alike, as a window search does. With
    m2 = d2 / METRIC_SCALE (a squared Mahalanobis distance when the prior states its
    covariance, else the distance in units of 2 % of the image side), the term is the
    log-density of a Student-t with ``dof`` degrees of freedom scaled by ``weight``:
    ``-weight * dof * log1p(m2 / dof)``, which is ``-weight * m2`` near the prediction and
    grows only logarithmically far from it, so an over-confident covariance cannot veto a
    match outright. Both directions are averaged where both rows carry a prediction; a pair
    of keypoints without any prediction gets 0.

    Args:
      d2_AB: [B, N, M] squared normalised distances of B's keypoints to A's predictions
        (:func:`cross_sqdist`); valid_A: [B, N] bool, rows of d2_AB with a prediction.
      d2_BA: [B, M, N] the same from B's predictions in A; valid_B: [B, M] bool.
      weight, dof: positive scalars.

    Returns:
      [B, N, M] float32, <= 0.
    """
    chex.assert_rank([d2_AB, d2_BA], 3)
    chex.assert_shape(d2_BA, (d2_AB.shape[0], d2_AB.shape[2], d2_AB.shape[1]))
    chex.assert_shape(valid_A, d2_AB.shape[:2])
    chex.assert_shape(valid_B, d2_BA.shape[:2])

    def rho(d2):
        return dof * jnp.log1p(d2 / (uncertainty.METRIC_SCALE * dof))

    vA = valid_A.astype(d2_AB.dtype)[:, :, None]             # [B, N, 1]
    vB = jnp.swapaxes(valid_B.astype(d2_AB.dtype)[:, :, None], 1, 2)  # [B, 1, M]
    total = vA * rho(d2_AB) + vB * rho(jnp.swapaxes(d2_BA, 1, 2))
    return -weight * total / jnp.maximum(vA + vB, 1.0)


def _pointwise_sqdist(pred: Array, other: Array, size_other: Array, metric: Array | None) -> Array:
    """|M_k (x_k - p_k)|^2 for matched rows k: pred, other [B, K, 2] pixels, size_other [B, 2]
    (H, W), metric None or [B, K, 2, 2] -> [B, K] in normalised units (as :func:`cross_sqdist`)."""
    wh = _size_wh(size_other, pred.dtype)                                # [B, 1, 2]
    d = other / wh - pred / wh
    if metric is not None:
        d = jnp.einsum("bkij,bkj->bki", metric.astype(d.dtype), d)
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]


def match_prior_distances(prior: Prior, matches0: Array) -> tuple[Array, Array]:
    """How far each match lies from the prior's predictions, in the units of the assignment
    prior: m2 = d2 / METRIC_SCALE, a squared Mahalanobis distance when the prior states its
    covariance (a line distance over its standard deviation, squared, for the epipolar prior),
    else the squared distance in units of 2 % of the image side.

    Args:
      prior: a batched :class:`Prior` ([B, N, ...] / [B, M, ...] fields, pixels).
      matches0: [B, N] int, the index in B of each keypoint of A's match, -1 for none.

    Returns:
      (m2_AB [B, N], m2_BA [B, N]) float32: A's prediction to its match in B, and that match's
      prediction in A back to A's keypoint; 0 where unmatched or where that side's row has no
      prediction (``valid`` False), so a gate on them never drops such a match.
    """
    chex.assert_rank(matches0, 2)
    chex.assert_shape(prior.pred_AB, (*matches0.shape, 2))
    matched = matches0 >= 0
    j = jnp.maximum(matches0, 0)
    take = lambda x: jnp.take_along_axis(x, j.reshape(*j.shape, *([1] * (x.ndim - 2))), 1)  # rows j of B
    kpts_Bj = take(prior.kpts_B)
    m_AB = _pointwise_sqdist(prior.pred_AB, kpts_Bj, prior.size_B, prior.metric_AB)
    m_BA = _pointwise_sqdist(take(prior.pred_BA), prior.kpts_A, prior.size_A,
                             None if prior.metric_BA is None else take(prior.metric_BA))
    ok_AB = matched & prior.valid_A.astype(bool)
    ok_BA = matched & take(prior.valid_B.astype(bool))
    scale = uncertainty.METRIC_SCALE
    return (jnp.where(ok_AB, m_AB / scale, 0.0).astype(jnp.float32),
            jnp.where(ok_BA, m_BA / scale, 0.0).astype(jnp.float32))


def gate_matches(prior: Prior, matches0: Array, matches1: Array, gate) -> tuple[Array, Array]:
    """Drop the matches that the prior rules out: m2 > `gate` in either direction
    (:func:`match_prior_distances`), as a VIO front end gates data association with a
    chi-square test on its predicted covariance (chi2 with 2 degrees of freedom: 9.21 keeps
    99 % of correct matches of a well-calibrated point prior).

    Args:
      prior: batched :class:`Prior`; matches0 [B, N], matches1 [B, M] int (-1 = none), mutual.
      gate: scalar (may be traced); <= 0 keeps every match.

    Returns:
      (matches0, matches1) with the gated pairs set to -1 on both sides.
    """
    m2_AB, m2_BA = match_prior_distances(prior, matches0)
    gate = jnp.asarray(gate, jnp.float32)
    keep0 = (matches0 >= 0) & ((gate <= 0) | ((m2_AB <= gate) & (m2_BA <= gate)))
    i = jnp.maximum(matches1, 0)
    keep1 = (matches1 >= 0) & (jnp.take_along_axis(keep0.astype(jnp.int32), i, 1) > 0)
    return (jnp.where(keep0, matches0, -1).astype(matches0.dtype),
            jnp.where(keep1, matches1, -1).astype(matches1.dtype))


def fundamental_lines(kpts_A: Array, F_AB: Array, size_B) -> tuple[Array, Array, Array]:
    """The line F_AB p_A in B of each keypoint of A, as a point and a metric (see :class:`Prior`).

    Args:
      kpts_A: [N, 2] pixels.  F_AB: [3, 3] with p_B^T F_AB p_A = 0 for corresponding pixels
        (homogeneous; any scale, e.g. ``cv2.findFundamentalMat(p_A, p_B)``).
      size_B: (H, W) of image B; the line distance is measured in B's normalised coordinates.

    Returns:
      pred: [N, 2] pixels, the point of each line closest to B's image centre; metric:
      [N, 2, 2] rows [n; 0] with n the line's unit normal in normalised coordinates (so
      d2 = (n . (x - pred))^2 is the squared normalised distance to the line); valid: [N] bool
      (False: a degenerate line, e.g. a keypoint at the epipole; pred 0, metric identity).
    """
    kpts_A = jnp.asarray(kpts_A)
    dtype = kpts_A.dtype
    F_AB = jnp.asarray(F_AB, dtype)
    wh = jnp.asarray(size_B, dtype)[::-1]
    pA = jnp.concatenate([kpts_A, jnp.ones_like(kpts_A[:, :1])], -1)
    lines = pA @ F_AB.T  # [N, 3]: a u + b v + c = 0 in B's pixels
    # in normalised coordinates u = W x, v = H y: (a W) x + (b H) y + c = 0
    ln = lines * jnp.concatenate([wh, jnp.ones((1,), dtype)])
    nrm2 = jnp.sum(ln[:, :2] ** 2, -1)
    ok = nrm2 > 1e-12 * jnp.maximum(jnp.sum(ln**2, -1), jnp.finfo(dtype).tiny)
    inv = jax.lax.rsqrt(jnp.where(ok, nrm2, 1.0))
    n, c = ln[:, :2] * inv[:, None], ln[:, 2] * inv                    # unit normal, offset
    centre = jnp.full((2,), 0.5, dtype)
    foot = centre - (n @ centre + c)[:, None] * n                       # [N, 2] normalised
    metric = jnp.stack([n, jnp.zeros_like(n)], -2)                      # rows [n; 0]
    ok = ok & jnp.all(jnp.isfinite(foot), -1) & jnp.all(jnp.isfinite(metric), (-2, -1))
    eye = jnp.broadcast_to(jnp.eye(2, dtype=dtype), metric.shape)
    return (jnp.where(ok[:, None], foot * wh, 0.0), jnp.where(ok[:, None, None], metric, eye), ok)


def epipolar_lines(kpts_A: Array, K_A: Array, K_B: Array, T_AB: Array, size_B,
                   min_baseline: float = 1e-6) -> tuple[Array, Array, Array]:
    """The epipolar line in B of each keypoint of A, as a point and a metric (see :class:`Prior`).

    Args:
      kpts_A: [N, 2] pixels.  K_A, K_B: [3, 3].  T_AB: [4, 4] (X_B = R X_A + t).
      size_B: (H, W) of image B; the line distance is measured in B's normalised coordinates.
      min_baseline: if |t| <= min_baseline (in T_AB's units) the rotation-only homography
        K_B R K_A^-1 predicts a point instead (exact for a pure rotation).

    Returns:
      pred: [N, 2] pixels, the point of each line closest to B's image centre (or the
        rotation-only prediction); metric: [N, 2, 2]; valid: [N] bool (False: degenerate line;
        pred 0, metric identity).
    """
    kpts_A = jnp.asarray(kpts_A)
    dtype = kpts_A.dtype
    K_A, K_B, T_AB = (jnp.asarray(v, dtype) for v in (K_A, K_B, T_AB))
    foot, metric_line, ok_line = fundamental_lines(kpts_A, fundamental_matrix(K_A, K_B, T_AB), size_B)
    # degenerate baseline: pure-rotation homography, a point prediction
    H_inf = K_B @ T_AB[:3, :3] @ jnp.linalg.inv(K_A)
    pred_h, ok_h = warp_points_homography(kpts_A, H_inf)
    rot_only = jnp.linalg.norm(T_AB[:3, 3]) <= min_baseline
    eye = jnp.broadcast_to(jnp.eye(2, dtype=dtype), metric_line.shape)
    pred = jnp.where(rot_only, pred_h, foot)
    metric = jnp.where(rot_only, eye, metric_line)
    valid = (jnp.where(rot_only, ok_h, ok_line) & jnp.all(jnp.isfinite(pred), -1)
             & jnp.all(jnp.isfinite(metric), (-2, -1)))
    return (jnp.where(valid[:, None], pred, 0.0), jnp.where(valid[:, None, None], metric, eye), valid)


def epipolar_sqdist(kpts_A: Array, kpts_B: Array, K_A: Array, K_B: Array, T_AB: Array,
                    size_B, min_baseline: float = 1e-6) -> tuple[Array, Array]:
    """Squared normalised distance of each keypoint of B to the epipolar line of each of A.

    kpts_A: [N, 2], kpts_B: [M, 2] pixels; see :func:`epipolar_lines` for the rest.
    Returns d2: [N, M]; valid: [N] bool (False rows are all zeros).
    """
    pred, metric, valid = epipolar_lines(kpts_A, K_A, K_B, T_AB, size_B, min_baseline)
    return cross_sqdist(pred, valid, kpts_B, size_B, metric), valid


# ----------------------------------------------------------------------------- builders

def _check_kpts(name: str, kpts, dims, key: str) -> Array:
    kpts = np.asarray(kpts) if checks.is_concrete(kpts) else jnp.asarray(kpts)
    checks.check_shape(name, kpts, (key, 2), dims)
    checks.check_floating(name, kpts)
    checks.check_nonempty(name, kpts)
    checks.check_finite(name, kpts)
    # the dtype jnp.asarray would give (float64 -> float32 unless jax_enable_x64)
    return kpts.astype(jax.dtypes.canonicalize_dtype(kpts.dtype)) if isinstance(kpts, np.ndarray) else kpts


def _concrete(*xs) -> bool:
    return all(checks.is_concrete(x) for x in jax.tree.leaves(xs))


def _as_arrays(dtype, *xs) -> tuple:
    """`xs` as NumPy arrays of `dtype` on the host (padded and passed to a compiled core), or
    as JAX arrays when any is traced (the builder inside the caller's jit); None stays None."""
    as_arr = np.asarray if _concrete(*xs) else jnp.asarray
    return tuple(None if x is None else as_arr(x, dtype) for x in xs)


def _run_bucketed(core, rows_A: tuple, rows_B: tuple, shared: tuple, pad_to: int | None = None, **static):
    """``core(*rows_A, *rows_B, *shared, **static)`` -> (pred_AB, valid_A, pred_BA, valid_B,
    metric_AB, metric_BA), with the per-keypoint inputs padded to their bucket (one
    compilation per bucket, not per keypoint count), or both to `pad_to` rows, and the outputs
    cropped to NumPy.
    Under a trace (the builder inside the caller's jit) the core runs on the arrays as given."""
    if not _concrete(*rows_A, *rows_B, *shared):
        return core(*rows_A, *rows_B, *shared, **static)
    nA, nB = len(rows_A[0]), len(rows_B[0])
    NA, NB = padded_sizes(nA, nB, pad_to)
    out = core(*(pad_rows(np.asarray(x), NA) for x in rows_A), *(pad_rows(np.asarray(x), NB) for x in rows_B),
               *shared, **static)
    pred_AB, valid_A, pred_BA, valid_B, metric_AB, metric_BA = (None if x is None else np.asarray(x) for x in out)
    crop = lambda x, n: None if x is None else x[:n]  # noqa: E731
    return (crop(pred_AB, nA), crop(valid_A, nA), crop(pred_BA, nB), crop(valid_B, nB),
            crop(metric_AB, nA), crop(metric_BA, nB))


def _make(kpts_A, kpts_B, out, size_A, size_B) -> Prior:
    pred_AB, valid_A, pred_BA, valid_B, metric_AB, metric_BA = out
    dtype = kpts_A.dtype
    as_size = (lambda s: np.asarray(s, dtype)) if _concrete(size_A, size_B) else (lambda s: jnp.asarray(s, dtype))
    return Prior(kpts_A, kpts_B, pred_AB, valid_A, pred_BA, valid_B, as_size(size_A), as_size(size_B),
                 metric_AB, metric_BA)


def _clean(pred: Array, valid: Array) -> tuple[Array, Array]:
    """valid only where the prediction is finite; invalid predictions set to 0."""
    valid = jnp.asarray(valid, bool) & jnp.all(jnp.isfinite(pred), -1)
    return jnp.where(valid[..., None], pred, 0.0), valid


def _warp_both(kpts_A, z_A, kpts_B, z_B, K_A, K_B, T_AB, width=None):
    """Predictions both ways; `width` (see :func:`_width`) adds the per-keypoint covariance
    metrics of :mod:`jaxglue.uncertainty`, None gives a point prior."""
    pred_AB, _, valid_A = warp_points_with_depth(kpts_A, z_A, K_A, K_B, T_AB)
    pred_AB, valid_A = _clean(pred_AB, valid_A & (z_A > 0))
    metric_AB = metric_BA = None
    if width is not None:
        pose_cov, depth_std_rel, keypoint_std_px, size_A, size_B = width
        metric_AB = uncertainty.covariance_metric(uncertainty.predicted_covariance(
            kpts_A, z_A, K_A, K_B, T_AB, pose_cov, depth_std_rel, keypoint_std_px), size_B)
    if z_B is None:
        pred_BA, valid_B = jnp.zeros_like(kpts_B), jnp.zeros(kpts_B.shape[0], bool)
        if width is not None:
            metric_BA = jnp.broadcast_to(jnp.eye(2, dtype=kpts_B.dtype), (kpts_B.shape[0], 2, 2))
    else:
        pred_BA, _, valid_B = warp_points_with_depth(kpts_B, z_B, K_B, K_A, se3_inverse(T_AB))
        pred_BA, valid_B = _clean(pred_BA, valid_B & (z_B > 0))
        if width is not None:
            metric_BA = uncertainty.covariance_metric(uncertainty.predicted_covariance(
                kpts_B, z_B, K_B, K_A, T_AB, pose_cov, depth_std_rel, keypoint_std_px, inverse=True), size_A)
    return pred_AB, valid_A, pred_BA, valid_B, metric_AB, metric_BA


@partial(jax.jit, static_argnames=("depth_mode",))
def _depth_core(kpts_A, kpts_B, depth_A, depth_B, K_A, K_B, T_AB, width, depth_mode):
    z_A, _ = sample_depth(depth_A, kpts_A, depth_mode)
    z_B = None if depth_B is None else sample_depth(depth_B, kpts_B, depth_mode)[0]
    return _warp_both(kpts_A, z_A, kpts_B, z_B, K_A, K_B, T_AB, width)


@jax.jit
def _keypoint_depth_core(kpts_A, z_A, kpts_B, z_B, K_A, K_B, T_AB, width):
    return _warp_both(kpts_A, z_A, kpts_B, z_B, K_A, K_B, T_AB, width)


def _width(pose_cov, depth_std_rel, keypoint_std_px, size_A, size_B, dtype):
    """The covariance arguments checked and packed for the cores: None without `pose_cov`, else
    (pose_cov, depth_std_rel, keypoint_std_px, size_A, size_B) as arrays (the sizes normalise
    the metrics)."""
    if pose_cov is None:
        return None
    uncertainty.check_pose_covariance("pose_cov", pose_cov)
    for name, v, strict in (("depth_std_rel", depth_std_rel, False), ("keypoint_std_px", keypoint_std_px, True)):
        if checks.is_concrete(v):
            f = float(np.asarray(v))
            if not np.isfinite(f) or f < 0 or (strict and f == 0):
                raise ValueError(f"{name}: expected a finite number {'> 0' if strict else '>= 0'}, got {v!r}")
    return _as_arrays(dtype, pose_cov, depth_std_rel, keypoint_std_px, size_A, size_B)


@jax.jit
def _homography_core(kpts_A, kpts_B, H_AB):
    pred_AB, valid_A = _clean(*warp_points_homography(kpts_A, H_AB))
    pred_BA, valid_B = _clean(*warp_points_homography(kpts_B, jnp.linalg.inv(H_AB)))
    return pred_AB, valid_A, pred_BA, valid_B, None, None


def _band_metric(metric: Array, std: Array, rot_only: Array) -> Array:
    """Line metrics [N, 2, 2] scaled to a band of std `std` [N] (normalised units): |M d|^2 =
    c (n.d)^2 / std^2, c = uncertainty.METRIC_SCALE, as a point metric encodes a covariance.
    The rotation-only fallback (a point prediction) keeps its identity metric."""
    scale = jnp.sqrt(uncertainty.METRIC_SCALE) / jnp.maximum(std, 1e-6)
    return jnp.where(rot_only, metric, metric * scale[:, None, None])


@partial(jax.jit, static_argnames=("min_baseline",))
def _epipolar_core(kpts_A, kpts_B, K_A, K_B, T_AB, size_A, size_B, width, min_baseline):
    pred_AB, metric_AB, valid_A = epipolar_lines(kpts_A, K_A, K_B, T_AB, size_B, min_baseline)
    pred_BA, metric_BA, valid_B = epipolar_lines(kpts_B, K_B, K_A, se3_inverse(T_AB), size_A, min_baseline)
    if width is not None:
        pose_cov, keypoint_std_px = width
        rot_only = jnp.linalg.norm(T_AB[:3, 3]) <= min_baseline
        std_AB = uncertainty.epipolar_line_std(kpts_A, K_A, K_B, T_AB, pose_cov, size_B, keypoint_std_px)
        std_BA = uncertainty.epipolar_line_std(kpts_B, K_B, K_A, T_AB, pose_cov, size_A, keypoint_std_px,
                                               inverse=True)
        metric_AB = _band_metric(metric_AB, std_AB, rot_only)
        metric_BA = _band_metric(metric_BA, std_BA, rot_only)
    return pred_AB, valid_A, pred_BA, valid_B, metric_AB, metric_BA


def prior_from_warps(kpts_A: Array, kpts_B: Array, kpts_AB: Array, valid_A: Array,
                     kpts_BA: Array, valid_B: Array, size_A, size_B) -> Prior:
    """Prior from predicted positions computed elsewhere (any motion model).

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels; kpts_AB: [N_A, 2] A's predictions in B with
    valid_A: [N_A]; kpts_BA: [N_B, 2] B's predictions in A with valid_B: [N_B]; sizes (H, W).
    Non-finite predictions are marked invalid.
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    checks.check_shape("kpts_AB", kpts_AB, ("N_A", 2), dims)
    checks.check_shape("kpts_BA", kpts_BA, ("N_B", 2), dims)
    checks.check_shape("valid_A", valid_A, ("N_A",), dims)
    checks.check_shape("valid_B", valid_B, ("N_B",), dims)
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    kpts_AB, kpts_BA = (jnp.asarray(x, kpts_A.dtype) for x in (kpts_AB, kpts_BA))
    out = (*_clean(kpts_AB, valid_A), *_clean(kpts_BA, valid_B), None, None)
    return _make(kpts_A, kpts_B, out, size_A, size_B)


def prior_from_depth(kpts_A: Array, kpts_B: Array, depth_A: Array, depth_B: Array | None,
                     K_A: Array, K_B: Array, T_AB: Array, size_A=None, size_B=None,
                     depth_mode: str = "bilinear", pose_cov: Array | None = None,
                     depth_std_rel: float = 0.01, keypoint_std_px: float = 1.0, *,
                     pad_to: int | None = None) -> Prior:
    """The paper's prior: warp keypoints with depth and the estimated motion T_AB.

    Args:
      kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels.
      depth_A: [H_A, W_A], depth_B: [H_B, W_B] z-depth in metres (0 = invalid), or
        depth_B = None when only A has depth: then B's rows (d2_BA) are uninformative.
      K_A, K_B: [3, 3].  T_AB: [4, 4] estimated motion, X_B = R X_A + t (e.g. from
        :func:`jaxglue.imu.relative_pose`).
      size_A, size_B: (H, W) of the images the keypoints live in; default: the depth shapes.
      depth_mode: "bilinear" or "nearest", see :func:`jaxglue.geometry.sample_depth`.
      pose_cov: None (a point prior: the model's learned width applies) or the [6, 6]
        covariance of T_AB's error over (rotation vector rad, translation m), the error
        applied as (exp(dtheta) R, t + dt): every row then carries its own 2x2 width
        (``metric_AB`` / ``metric_BA``), see :mod:`jaxglue.uncertainty`.
      depth_std_rel: with pose_cov, the depth's std as a fraction of the depth.
      keypoint_std_px: with pose_cov, the keypoints' localisation std (pixels, > 0).
      pad_to: keyword; pad both keypoint sets to this many rows instead of their buckets
        (``jaxglue.padding.padded_sizes``): one compiled shape for every count up to it.

    Returns:
      Prior with invalid-depth / behind-camera rows uninformative.
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    dtype = kpts_A.dtype
    checks.check_depth("depth_A", depth_A)
    if depth_B is not None:
        checks.check_depth("depth_B", depth_B)
    checks.check_intrinsics("K_A", K_A)
    checks.check_intrinsics("K_B", K_B)
    checks.check_pose("T_AB", T_AB)
    if size_A is None:
        size_A = np.shape(depth_A)
    if size_B is None:
        if depth_B is None:
            raise ValueError("size_B: required when depth_B is None")
        size_B = np.shape(depth_B)
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    for name, depth, size in (("depth_A", depth_A, size_A), ("depth_B", depth_B, size_B)):
        if depth is not None and checks.is_concrete(size) and tuple(np.shape(depth)) != tuple(int(v) for v in np.asarray(size)):
            raise ValueError(f"{name}: a {np.shape(depth)[1]}x{np.shape(depth)[0]} (W x H) depth map for a "
                             f"{int(size[1])}x{int(size[0])} image (size_{name[-1]} = (H, W) = {tuple(size)}); the "
                             f"depth must be registered to the image at its resolution (K applies to both)")
    if depth_mode not in ("bilinear", "nearest"):
        raise ValueError(f"depth_mode: expected 'bilinear' or 'nearest', got {depth_mode!r}")
    width = _width(pose_cov, depth_std_rel, keypoint_std_px, size_A, size_B, dtype)
    depth_A, depth_B, K_A, K_B, T_AB = _as_arrays(dtype, depth_A, depth_B, K_A, K_B, T_AB)
    out = _run_bucketed(_depth_core, (kpts_A,), (kpts_B,), (depth_A, depth_B, K_A, K_B, T_AB, width),
                        pad_to=pad_to, depth_mode=depth_mode)
    return _make(kpts_A, kpts_B, out, size_A, size_B)


def prior_from_keypoint_depth(kpts_A: Array, z_A: Array, kpts_B: Array, z_B: Array | None,
                              K_A: Array, K_B: Array, T_AB: Array, size_A, size_B,
                              pose_cov: Array | None = None, depth_std_rel: float = 0.01,
                              keypoint_std_px: float = 1.0, *, pad_to: int | None = None) -> Prior:
    """The paper's prior from depth known at the keypoints (SLAM map points, stereo, or a
    depth map sampled once): warp with z and the estimated motion T_AB.

    Args:
      kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels.
      z_A: [N_A], z_B: [N_B] z-depth of each keypoint in metres, 0 = unknown (that row is
        uninformative); z_B = None when only A's depths are known.
      K_A, K_B: [3, 3].  T_AB: [4, 4] estimated motion, X_B = R X_A + t.
      size_A, size_B: (H, W) of the images.
      pose_cov, depth_std_rel, keypoint_std_px: the per-keypoint width, as in
        :func:`prior_from_depth`.
      pad_to: keyword; pad both keypoint sets to this many rows instead of their buckets
        (``jaxglue.padding.padded_sizes``): one compiled shape for every count up to it.

    Returns:
      Prior (the same as :func:`prior_from_depth` with the depth maps sampled at the keypoints).
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    dtype = kpts_A.dtype
    z_A, z_B, K_A, K_B, T_AB = _as_arrays(dtype, z_A, np.zeros(kpts_B.shape[0]) if z_B is None else z_B,
                                          K_A, K_B, T_AB)
    checks.check_shape("z_A", z_A, ("N_A",), dims)
    checks.check_finite("z_A", z_A)
    checks.check_shape("z_B", z_B, ("N_B",), dims)
    checks.check_finite("z_B", z_B)
    if checks.is_concrete(z_A) and (np.any(np.asarray(z_A) < 0) or np.any(np.asarray(z_B) < 0)):
        raise ValueError("z_A / z_B: depths must be >= 0 (0 = unknown)")
    checks.check_intrinsics("K_A", K_A)
    checks.check_intrinsics("K_B", K_B)
    checks.check_pose("T_AB", T_AB)
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    width = _width(pose_cov, depth_std_rel, keypoint_std_px, size_A, size_B, dtype)
    out = _run_bucketed(_keypoint_depth_core, (kpts_A, z_A), (kpts_B, z_B), (K_A, K_B, T_AB, width),
                        pad_to=pad_to)
    return _make(kpts_A, kpts_B, out, size_A, size_B)


def prior_from_homography(kpts_A: Array, kpts_B: Array, H_AB: Array, size_A, size_B, *,
                          pad_to: int | None = None) -> Prior:
    """Prior of a homography pair: p_B ~ H_AB p_A (and H_AB^-1 for B -> A).

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels; H_AB: [3, 3] (e.g. a noisy HPatches H);
    sizes (H, W). Points mapped to or beyond the line at infinity get uninformative rows.
    pad_to: as in :func:`prior_from_depth`.
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    checks.check_shape("H_AB", H_AB, (3, 3))
    checks.check_finite("H_AB", H_AB)
    if checks.is_concrete(H_AB) and abs(np.linalg.det(np.asarray(H_AB, np.float64))) < 1e-12:
        raise ValueError("H_AB: homography is singular (det ~ 0)")
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    H, = _as_arrays(kpts_A.dtype, H_AB)
    out = _run_bucketed(_homography_core, (kpts_A,), (kpts_B,), (H,), pad_to=pad_to)
    return _make(kpts_A, kpts_B, out, size_A, size_B)


def prior_from_epipolar(kpts_A: Array, kpts_B: Array, K_A: Array, K_B: Array, T_AB: Array,
                        size_A, size_B, min_baseline: float = 1e-6, pose_cov: Array | None = None,
                        keypoint_std_px: float = 1.0, *, pad_to: int | None = None) -> Prior:
    """Depth-free prior: distances to epipolar lines under the estimated motion T_AB.

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels; K_A, K_B: [3, 3]; T_AB: [4, 4]; sizes (H, W).
    See :func:`epipolar_lines` (including the zero-baseline fallback). The prior carries a
    line metric per row (``metric_AB`` / ``metric_BA``).
    pose_cov: optional [6, 6] covariance of T_AB's error (:mod:`jaxglue.uncertainty`): each
      line then becomes a band whose width follows the uncertainty
      (:func:`jaxglue.uncertainty.epipolar_line_std`, with ``keypoint_std_px``); without it a
      line has the fixed width a point prior has (2 % of the image side).
    pad_to: as in :func:`prior_from_depth`.
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    checks.check_intrinsics("K_A", K_A)
    checks.check_intrinsics("K_B", K_B)
    checks.check_pose("T_AB", T_AB)
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    dtype = kpts_A.dtype
    width = _width(pose_cov, 0.0, keypoint_std_px, size_A, size_B, dtype)
    width = None if width is None else (width[0], width[2])
    shared = _as_arrays(dtype, K_A, K_B, T_AB, size_A, size_B) + (width,)
    out = _run_bucketed(_epipolar_core, (kpts_A,), (kpts_B,), shared, pad_to=pad_to,
                        min_baseline=float(min_baseline))
    return _make(kpts_A, kpts_B, out, size_A, size_B)


@jax.jit
def _fundamental_core(kpts_A, line_std_A, kpts_B, line_std_B, F_AB, size_A, size_B, band_px):
    def side(kpts, line_std, F, size):
        pred, metric, valid = fundamental_lines(kpts, F, size)
        # the band (px, with the line's own uncertainty in quadrature), in the normalised units
        # the metric measures: |n / (W, H)| per px
        px = jnp.sqrt(band_px**2 + line_std**2)
        std = px * jnp.linalg.norm(metric[:, 0, :] / jnp.asarray(size, kpts.dtype)[::-1], axis=-1)
        metric = jnp.where(valid[:, None, None], _band_metric(metric, std, jnp.asarray(False)), metric)
        return pred, valid, metric

    pred_AB, valid_A, metric_AB = side(kpts_A, line_std_A, F_AB, size_B)
    pred_BA, valid_B, metric_BA = side(kpts_B, line_std_B, F_AB.T, size_A)
    return pred_AB, valid_A, pred_BA, valid_B, metric_AB, metric_BA


def prior_from_fundamental(kpts_A: Array, kpts_B: Array, F_AB: Array, size_A, size_B,
                           band_px: float = 2.0, line_std_px=None, *, pad_to: int | None = None) -> Prior:
    """Prior from a fundamental matrix alone (no intrinsics, pose or depth): each keypoint's
    epipolar line in the other image, as a band `band_px` pixels wide (one standard deviation
    across the line).

    line_std_px: optional (std_A [N_A], std_B [N_B]) pixels, how uncertain each keypoint's line
    itself is (an estimated F: :func:`jaxglue.two_pass.epipolar_line_std`); added to `band_px`
    in quadrature, so a poorly constrained line gets a wider band.

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels; F_AB: [3, 3] with p_B^T F_AB p_A = 0 (e.g.
    ``cv2.findFundamentalMat(p_A, p_B)``, any scale); sizes (H, W). B's keypoints get the lines
    F_AB^T p_B in A. :func:`jaxglue.two_pass.match_two_pass` builds it from the matches of a
    first pass without a prior. A keypoint at the epipole gets an uninformative row.
    pad_to: as in :func:`prior_from_depth`.
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    if checks.is_concrete(F_AB):
        F = np.asarray(F_AB, np.float64)
        if F.shape != (3, 3):
            raise ValueError(f"F_AB: expected a [3, 3] fundamental matrix, got shape {F.shape}")
        if not np.all(np.isfinite(F)):
            raise ValueError("F_AB: contains NaN or inf")
        if not np.any(F):
            raise ValueError("F_AB: is all zeros (no epipolar geometry)")
    if not (math.isfinite(band_px) and band_px > 0):
        raise ValueError(f"band_px: expected a positive width in pixels, got {band_px!r}")
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    dtype = kpts_A.dtype
    if line_std_px is None:
        std_A, std_B = np.zeros(kpts_A.shape[:1], dtype), np.zeros(kpts_B.shape[:1], dtype)
    else:
        if not isinstance(line_std_px, (tuple, list)) or len(line_std_px) != 2:
            raise ValueError("line_std_px: expected (std_A [N_A], std_B [N_B]) in pixels, or None")
        # NumPy on the host (padded to the bucket before the compiled core), JAX under a trace
        std_A, std_B = _as_arrays(dtype, *line_std_px)
        for name, x, n in (("line_std_px[0]", std_A, "N_A"), ("line_std_px[1]", std_B, "N_B")):
            checks.check_shape(name, x, (n,), dims)
            checks.check_finite(name, x)
            if checks.is_concrete(x) and np.any(np.asarray(x) < 0):
                raise ValueError(f"{name}: expected standard deviations >= 0 pixels")
    if checks.is_concrete(F_AB):  # scale-free: unit Frobenius norm keeps float32 well inside range
        F_AB = np.asarray(F_AB, np.float64) / np.linalg.norm(np.asarray(F_AB, np.float64))
    shared = _as_arrays(dtype, F_AB, size_A, size_B, band_px)
    out = _run_bucketed(_fundamental_core, (kpts_A, std_A), (kpts_B, std_B), shared, pad_to=pad_to)
    return _make(kpts_A, kpts_B, out, size_A, size_B)


def no_motion_prior(kpts_A, kpts_B, size_A, size_B) -> Prior:
    """A prior without a motion estimate: every row uninformative (the model keeps its self
    prior, which needs only the keypoints). ``jaxglue.match(prior=None)`` runs this, so a
    prior-trained model uses the same compiled code with and without an estimate."""
    kA, kB = np.asarray(kpts_A, np.float32), np.asarray(kpts_B, np.float32)
    return Prior(kA, kB, np.zeros_like(kA), np.zeros(len(kA), bool), np.zeros_like(kB), np.zeros(len(kB), bool),
                 np.asarray(size_A, np.float32), np.asarray(size_B, np.float32))


def with_identity_metric(prior: Prior) -> Prior:
    """A point prior (NumPy) with identity metric rows: the same distances, but the fields of an
    epipolar or covariance prior, so that the two stack into one batch."""
    if prior.metric_AB is not None:
        return prior
    eye = np.eye(2, dtype=np.float32)
    return prior._replace(metric_AB=np.broadcast_to(eye, (*np.shape(prior.pred_AB), 2)),
                          metric_BA=np.broadcast_to(eye, (*np.shape(prior.pred_BA), 2)))


def pad_prior(prior: Prior, NA: int, NB: int, with_metric: bool = False) -> Prior:
    """One pair's prior (NumPy) padded to NA / NB keypoints: padded rows are uninformative.
    `with_metric`: a point prior gets identity metrics (:func:`with_identity_metric`)."""
    if with_metric:
        prior = with_identity_metric(prior)
    f32 = lambda x, n: pad_rows(np.asarray(x, np.float32), n)  # noqa: E731
    metric = lambda m, n: None if m is None else pad_rows(np.asarray(m, np.float32), n, np.eye(2))  # noqa: E731
    return Prior(f32(prior.kpts_A, NA), f32(prior.kpts_B, NB), f32(prior.pred_AB, NA),
                 pad_rows(np.asarray(prior.valid_A, bool), NA), f32(prior.pred_BA, NB),
                 pad_rows(np.asarray(prior.valid_B, bool), NB),
                 np.asarray(prior.size_A, np.float32), np.asarray(prior.size_B, np.float32),
                 metric(prior.metric_AB, NA), metric(prior.metric_BA, NB))


def stack_priors(priors) -> Prior:
    """Priors of equal padded shapes -> one batched prior (a leading [B] on every field)."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *priors)
