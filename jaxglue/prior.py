"""The spatial distribution prior: where each keypoint is expected to be in the other image.

A motion estimate (IMU/odometry pose ``T_AB`` with depth, a homography, or a pose without
depth) predicts, for keypoint i of A, a location in B. The prior handed to the matcher is the
matrix of squared distances d2[i, j] between that prediction and keypoint j of B; attention
adds ``-d2 / sigma`` to its logits. All distances are taken in coordinates normalised by the
image size, x = u / W, y = v / H, so sigma is in normalised units (the paper's 0.1).

Decisions the paper leaves open:

* A keypoint without a usable prediction (invalid depth, warp behind the camera, a degenerate
  epipolar line) gets an *uninformative* row: all zeros, i.e. no bias, so softmax over j is
  the plain attention. ``Prior.valid_A`` / ``valid_B`` record which rows are informative.
* Self prior: d2 between keypoints of the same image (same normalisation).
* Depth-free prior (monocular VIO, beyond the paper): d2 is the squared distance of keypoint j
  of B to the epipolar line of keypoint i of A under T_AB. For a (near) zero baseline the
  epipolar geometry degenerates; the prediction then is the rotation-only homography
  ``K_B R K_A^-1``, which is exact for a pure rotation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import checks
from jaxglue.geometry import (fundamental_matrix, sample_depth, se3_inverse,
                              warp_points_homography, warp_points_with_depth)

Array = jax.Array


class Prior(NamedTuple):
    """Everything the matcher needs from a motion estimate (a pytree of arrays).

    d2_AB: [N_A, N_B] squared normalised distance of A's prediction in B to B's keypoints.
    d2_BA: [N_B, N_A] the same for B's keypoints predicted in A.
    d2_AA: [N_A, N_A], d2_BB: [N_B, N_B] self prior (intra-image squared distances).
    valid_A: [N_A] bool, rows of d2_AB that carry information (others are all 0).
    valid_B: [N_B] bool, rows of d2_BA that carry information.
    """

    d2_AB: Array
    d2_BA: Array
    d2_AA: Array
    d2_BB: Array
    valid_A: Array
    valid_B: Array


def _size_wh(size, dtype) -> Array:
    """(H, W) -> array [W, H] used to normalise (u, v)."""
    return jnp.asarray(size, dtype)[::-1]


def _check_size(name: str, size) -> None:
    checks.check_shape(name, size, (2,))
    if checks.is_concrete(size):
        s = np.asarray(size, np.float64)
        if not (np.all(np.isfinite(s)) and np.all(s > 0)):
            raise ValueError(f"{name}: image size (H, W) must be two positive numbers, got {tuple(s)}")


def normalize_keypoints(kpts: Array, size) -> Array:
    """Pixels [..., N, 2] -> normalised (u / W, v / H) for an image of size (H, W)."""
    kpts = jnp.asarray(kpts)
    return kpts / _size_wh(size, kpts.dtype)


def sqdist(x: Array, y: Array) -> Array:
    """Pairwise squared Euclidean distances.  x: [..., N, 2], y: [..., M, 2] -> [..., N, M].

    Computed from differences (not |x|^2 + |y|^2 - 2xy), so it is exact at 0 and never negative.
    """
    d = x[..., :, None, :] - y[..., None, :, :]
    return jnp.sum(d * d, -1)


def cross_sqdist(kpts_pred: Array, valid: Array, kpts_other: Array, size_other) -> Array:
    """Cross prior from predicted positions.

    Args:
      kpts_pred: [..., N, 2] predicted pixel positions in the other image.
      valid: [..., N] bool, False rows become uninformative (all zeros).
      kpts_other: [..., M, 2] the other image's keypoints (pixels).
      size_other: (H, W) of the other image.

    Returns:
      d2: [..., N, M] in normalised units.
    """
    d2 = sqdist(normalize_keypoints(kpts_pred, size_other), normalize_keypoints(kpts_other, size_other))
    return jnp.where(valid[..., :, None], d2, 0.0)


def self_sqdist(kpts: Array, size) -> Array:
    """Self prior: [..., N, 2] pixels -> [..., N, N] squared normalised distances."""
    x = normalize_keypoints(kpts, size)
    return sqdist(x, x)


def epipolar_sqdist(kpts_A: Array, kpts_B: Array, K_A: Array, K_B: Array, T_AB: Array,
                    size_B, min_baseline: float = 1e-6) -> tuple[Array, Array]:
    """Squared normalised distance of each keypoint of B to the epipolar line of each of A.

    Args:
      kpts_A: [N, 2], kpts_B: [M, 2] pixels.  K_A, K_B: [3, 3].  T_AB: [4, 4] (X_B = R X_A + t).
      size_B: (H, W) of image B; the line distance is measured in B's normalised coordinates.
      min_baseline: if |t| <= min_baseline (in T_AB's units) the rotation-only homography
        K_B R K_A^-1 is used instead (exact for a pure rotation).

    Returns:
      d2: [N, M]; valid: [N] bool (False rows are all zeros).
    """
    kpts_A, kpts_B = jnp.asarray(kpts_A), jnp.asarray(kpts_B)
    dtype = kpts_A.dtype
    K_A, K_B, T_AB = (jnp.asarray(v, dtype) for v in (K_A, K_B, T_AB))
    wh = _size_wh(size_B, dtype)
    F = fundamental_matrix(K_A, K_B, T_AB)
    pA = jnp.concatenate([kpts_A, jnp.ones_like(kpts_A[:, :1])], -1)
    lines = pA @ F.T  # [N, 3]: a u + b v + c = 0 in B's pixels
    # in normalised coordinates u = W x, v = H y: (a W) x + (b H) y + c = 0
    ln = lines * jnp.concatenate([wh, jnp.ones((1,), dtype)])
    nrm2 = jnp.sum(ln[:, :2] ** 2, -1)
    scale2 = jnp.sum(ln**2, -1)
    ok_line = nrm2 > 1e-12 * jnp.maximum(scale2, jnp.finfo(dtype).tiny)
    xB = normalize_keypoints(kpts_B, size_B)
    xBh = jnp.concatenate([xB, jnp.ones_like(xB[:, :1])], -1)
    num = (ln @ xBh.T) ** 2
    d2_epi = num / jnp.where(ok_line, nrm2, 1.0)[:, None]
    # degenerate baseline: pure-rotation homography
    H_inf = K_B @ T_AB[:3, :3] @ jnp.linalg.inv(K_A)
    pred, ok_h = warp_points_homography(kpts_A, H_inf)
    d2_rot = sqdist(normalize_keypoints(pred, size_B), xB)
    rot_only = jnp.linalg.norm(T_AB[:3, 3]) <= min_baseline
    d2 = jnp.where(rot_only, d2_rot, d2_epi)
    valid = jnp.where(rot_only, ok_h, ok_line) & jnp.all(jnp.isfinite(d2), -1)
    return jnp.where(valid[:, None], d2, 0.0), valid


# ----------------------------------------------------------------------------- builders

def _check_kpts(name: str, kpts, dims, key: str) -> Array:
    kpts = jnp.asarray(kpts)
    checks.check_shape(name, kpts, (key, 2), dims)
    checks.check_floating(name, kpts)
    checks.check_nonempty(name, kpts)
    checks.check_finite(name, kpts)
    return kpts


def _assemble(kpts_A, kpts_B, d2_AB, valid_A, d2_BA, valid_B, size_A, size_B) -> Prior:
    return Prior(d2_AB, d2_BA, self_sqdist(kpts_A, size_A), self_sqdist(kpts_B, size_B),
                 valid_A, valid_B)


def prior_from_warps(kpts_A: Array, kpts_B: Array, kpts_AB: Array, valid_A: Array,
                     kpts_BA: Array, valid_B: Array, size_A, size_B) -> Prior:
    """Prior from predicted positions computed elsewhere (any motion model).

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels; kpts_AB: [N_A, 2] A's predictions in B with
    valid_A: [N_A]; kpts_BA: [N_B, 2] B's predictions in A with valid_B: [N_B]; sizes (H, W).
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
    valid_A = jnp.asarray(valid_A, bool) & jnp.all(jnp.isfinite(kpts_AB), -1)
    valid_B = jnp.asarray(valid_B, bool) & jnp.all(jnp.isfinite(kpts_BA), -1)
    kpts_AB = jnp.where(valid_A[:, None], kpts_AB, 0.0)
    kpts_BA = jnp.where(valid_B[:, None], kpts_BA, 0.0)
    return _assemble(kpts_A, kpts_B, cross_sqdist(kpts_AB, valid_A, kpts_B, size_B), valid_A,
                     cross_sqdist(kpts_BA, valid_B, kpts_A, size_A), valid_B, size_A, size_B)


def prior_from_depth(kpts_A: Array, kpts_B: Array, depth_A: Array, depth_B: Array | None,
                     K_A: Array, K_B: Array, T_AB: Array, size_A=None, size_B=None,
                     depth_mode: str = "bilinear") -> Prior:
    """The paper's prior: warp keypoints with depth and the estimated motion T_AB.

    Args:
      kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels.
      depth_A: [H_A, W_A], depth_B: [H_B, W_B] z-depth in metres (0 = invalid), or
        depth_B = None when only A has depth: then B's rows (d2_BA) are uninformative.
      K_A, K_B: [3, 3].  T_AB: [4, 4] estimated motion, X_B = R X_A + t (e.g. from
        :func:`jaxglue.imu.relative_pose`).
      size_A, size_B: (H, W) of the images the keypoints live in; default: the depth shapes.
      depth_mode: "bilinear" or "nearest", see :func:`jaxglue.geometry.sample_depth`.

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
    K_A, K_B, T_AB = (jnp.asarray(v, dtype) for v in (K_A, K_B, T_AB))
    z_A, _ = sample_depth(jnp.asarray(depth_A, dtype), kpts_A, depth_mode)
    kpts_AB, _, valid_A = warp_points_with_depth(kpts_A, z_A, K_A, K_B, T_AB)
    if depth_B is None:
        valid_B = jnp.zeros(kpts_B.shape[0], bool)
        kpts_BA = kpts_B
    else:
        z_B, _ = sample_depth(jnp.asarray(depth_B, dtype), kpts_B, depth_mode)
        T_BA = se3_inverse(T_AB)
        kpts_BA, _, valid_B = warp_points_with_depth(kpts_B, z_B, K_B, K_A, T_BA)
    return _assemble(kpts_A, kpts_B, cross_sqdist(kpts_AB, valid_A, kpts_B, size_B), valid_A,
                     cross_sqdist(kpts_BA, valid_B, kpts_A, size_A), valid_B, size_A, size_B)


def prior_from_homography(kpts_A: Array, kpts_B: Array, H_AB: Array, size_A, size_B) -> Prior:
    """Prior of a homography pair: p_B ~ H_AB p_A (and H_AB^-1 for B -> A).

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels; H_AB: [3, 3] (e.g. a noisy HPatches H);
    sizes (H, W). Points mapped to or beyond the line at infinity get uninformative rows.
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
    H = jnp.asarray(H_AB, kpts_A.dtype)
    kpts_AB, valid_A = warp_points_homography(kpts_A, H)
    kpts_BA, valid_B = warp_points_homography(kpts_B, jnp.linalg.inv(H))
    return _assemble(kpts_A, kpts_B, cross_sqdist(kpts_AB, valid_A, kpts_B, size_B), valid_A,
                     cross_sqdist(kpts_BA, valid_B, kpts_A, size_A), valid_B, size_A, size_B)


def prior_from_epipolar(kpts_A: Array, kpts_B: Array, K_A: Array, K_B: Array, T_AB: Array,
                        size_A, size_B, min_baseline: float = 1e-6) -> Prior:
    """Depth-free prior: distances to epipolar lines under the estimated motion T_AB.

    kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels; K_A, K_B: [3, 3]; T_AB: [4, 4]; sizes (H, W).
    See :func:`epipolar_sqdist` (including the zero-baseline fallback).
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    checks.check_intrinsics("K_A", K_A)
    checks.check_intrinsics("K_B", K_B)
    checks.check_pose("T_AB", T_AB)
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    T_BA = se3_inverse(jnp.asarray(T_AB, kpts_A.dtype))
    d2_AB, valid_A = epipolar_sqdist(kpts_A, kpts_B, K_A, K_B, T_AB, size_B, min_baseline)
    d2_BA, valid_B = epipolar_sqdist(kpts_B, kpts_A, K_B, K_A, T_BA, size_A, min_baseline)
    return _assemble(kpts_A, kpts_B, d2_AB, valid_A, d2_BA, valid_B, size_A, size_B)


@jax.jit
def keypoint_depth_warps(kpts_A, z_A, kpts_B, z_B, K_A, K_B, T_AB, size_A, size_B):
    """Compiled core of :func:`prior_from_keypoint_depth` (no input checks).

    Returns (Prior, kpts_AB [N_A, 2], valid_A [N_A]): the prior and A's predicted positions in
    B, which guided-search baselines need as well. One compilation per keypoint count; the
    eager version spends ~30 ms per pair dispatching small ops.
    """
    kpts_AB, _, valid_A = warp_points_with_depth(kpts_A, z_A, K_A, K_B, T_AB)
    kpts_BA, _, valid_B = warp_points_with_depth(kpts_B, z_B, K_B, K_A, se3_inverse(T_AB))
    valid_A, valid_B = valid_A & (z_A > 0), valid_B & (z_B > 0)
    prior = _assemble(kpts_A, kpts_B, cross_sqdist(kpts_AB, valid_A, kpts_B, size_B), valid_A,
                      cross_sqdist(kpts_BA, valid_B, kpts_A, size_A), valid_B, size_A, size_B)
    return prior, kpts_AB, valid_A


def prior_from_keypoint_depth(kpts_A: Array, z_A: Array, kpts_B: Array, z_B: Array | None,
                              K_A: Array, K_B: Array, T_AB: Array, size_A, size_B) -> Prior:
    """The paper's prior from depth known at the keypoints (SLAM map points, stereo, or a
    depth map sampled once): warp with z and the estimated motion T_AB.

    Args:
      kpts_A: [N_A, 2], kpts_B: [N_B, 2] pixels.
      z_A: [N_A], z_B: [N_B] z-depth of each keypoint in metres, 0 = unknown (that row is
        uninformative); z_B = None when only A's depths are known.
      K_A, K_B: [3, 3].  T_AB: [4, 4] estimated motion, X_B = R X_A + t.
      size_A, size_B: (H, W) of the images.

    Returns:
      Prior (same as :func:`prior_from_depth` with the depth maps sampled at the keypoints).
    """
    dims: dict = {}
    kpts_A = _check_kpts("kpts_A", kpts_A, dims, "N_A")
    kpts_B = _check_kpts("kpts_B", kpts_B, dims, "N_B")
    dtype = kpts_A.dtype
    z_A = jnp.asarray(z_A, dtype)
    checks.check_shape("z_A", z_A, ("N_A",), dims)
    checks.check_finite("z_A", z_A)
    z_B = jnp.zeros(kpts_B.shape[0], dtype) if z_B is None else jnp.asarray(z_B, dtype)
    checks.check_shape("z_B", z_B, ("N_B",), dims)
    checks.check_finite("z_B", z_B)
    if checks.is_concrete(z_A) and (np.any(np.asarray(z_A) < 0) or np.any(np.asarray(z_B) < 0)):
        raise ValueError("z_A / z_B: depths must be >= 0 (0 = unknown)")
    checks.check_intrinsics("K_A", K_A)
    checks.check_intrinsics("K_B", K_B)
    checks.check_pose("T_AB", T_AB)
    _check_size("size_A", size_A)
    _check_size("size_B", size_B)
    K_A, K_B, T_AB, sA, sB = (jnp.asarray(v, dtype) for v in (K_A, K_B, T_AB, size_A, size_B))
    return keypoint_depth_warps(kpts_A, z_A, kpts_B, z_B, K_A, K_B, T_AB, sA, sB)[0]
