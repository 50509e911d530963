"""Rotations, rigid motions and the pinhole camera, as pure JAX functions.

Conventions (used everywhere in jaxglue):

* **Relative poses.** ``T_AB`` is a 4x4 SE(3) matrix that maps a point expressed in camera A's
  frame into camera B's frame: ``X_B = R @ X_A + t`` with ``R = T_AB[:3, :3]``,
  ``t = T_AB[:3, 3]``. This is the paper's warp direction (keypoints of A are warped into B).
  Composition therefore reads right to left: ``T_AC = T_BC @ T_AB``.
* **World poses.** Dataset ground truth is *camera-to-world* (TUM/ETH3D ``groundtruth.txt``,
  EuRoC, InteriorNet): a matrix ``pose`` with ``X_world = R @ X_cam + t``. We call such a
  matrix ``pose_A``, never ``T_..``, and get ``T_AB = inv(pose_B) @ pose_A``
  (:func:`relative_pose_from_world`).
* **Camera frame** is OpenCV's: x right, y down, z forward. Pixel coordinates are (u, v) =
  (column, row) with the centre of the top-left pixel at (0, 0).
* **Rotation vectors** use ``Exp(phi) = expm(hat(phi))``; perturbations are on the right,
  ``R_true = R_est @ Exp(dphi)``.
* **Quaternions** are Hamilton quaternions in either component order: ``"xyzw"`` (TUM,
  ETH3D, SciPy) or ``"wxyz"`` (EuRoC, InteriorNet, Eigen's constructor). Every function that
  takes or returns one has an ``order`` argument, there is no default guess.
* **Units.** Metres, radians, seconds, pixels. Depth maps hold z-depth in metres, 0 = invalid.

Every function works on float32 and float64 (the result follows the input dtype), broadcasts
over leading batch dims, is jit/vmap/grad-friendly and never produces NaN for finite inputs:
singular cases (zero angle, point behind the camera, invalid depth) are handled with
"double-where" guards and reported through validity masks instead.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import checks

Array = jax.Array
QuatOrder = Literal["xyzw", "wxyz"]
DepthMode = Literal["nearest", "bilinear"]


# ----------------------------------------------------------------------------- series helpers

def small_angle_threshold(dtype) -> float:
    """Angle (rad) below which the Taylor series replace the closed forms.

    The closed forms of :func:`so3_exp`, the Jacobians and the IMU kernels cancel
    catastrophically near 0. The series used instead keep 5 terms, so at this threshold their
    truncation error is ~3e-8 relative in float32 (theta = 1) and ~1e-18 in float64
    (theta = 0.1), while the closed forms above it lose at most ~20x (float32) and ~2000x
    (float64) of the dtype's epsilon to cancellation.
    """
    return 0.1 if jnp.dtype(dtype) == jnp.float64 else 1.0


def safe_angle(theta2: Array) -> tuple[Array, Array]:
    """(theta, small) from theta^2 with the double-where trick.

    `theta` is sqrt(theta2) where the angle is large and 1 where it is small, so the closed
    forms evaluated at it stay finite (and so do their gradients); callers then select the
    series value where `small` is True.
    """
    thr = small_angle_threshold(theta2.dtype)
    small = theta2 < thr * thr
    theta = jnp.sqrt(jnp.where(small, jnp.ones_like(theta2), theta2))
    return theta, small


def series(theta2: Array, coeffs: tuple[float, ...]) -> Array:
    """Evaluate sum_k coeffs[k] * theta2**k with Horner's rule."""
    acc = jnp.full_like(theta2, coeffs[-1])
    for c in coeffs[-2::-1]:
        acc = acc * theta2 + c
    return acc


# Taylor coefficients in theta^2 (5 terms each).
_SIN_OVER_T = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880)              # sin t / t
_ONE_MINUS_COS_OVER_T2 = (1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800)  # (1 - cos t) / t^2
_T_MINUS_SIN_OVER_T3 = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800)  # (t - sin t) / t^3


def _exp_coeffs(theta2: Array) -> tuple[Array, Array]:
    """a = sin t / t, b = (1 - cos t) / t^2."""
    t, small = safe_angle(theta2)
    a = jnp.where(small, series(theta2, _SIN_OVER_T), jnp.sin(t) / t)
    b = jnp.where(small, series(theta2, _ONE_MINUS_COS_OVER_T2), (1 - jnp.cos(t)) / (t * t))
    return a, b


def _jl_coeffs(theta2: Array) -> tuple[Array, Array]:
    """b = (1 - cos t) / t^2, c = (t - sin t) / t^3."""
    t, small = safe_angle(theta2)
    b = jnp.where(small, series(theta2, _ONE_MINUS_COS_OVER_T2), (1 - jnp.cos(t)) / (t * t))
    c = jnp.where(small, series(theta2, _T_MINUS_SIN_OVER_T3), (t - jnp.sin(t)) / (t * t * t))
    return b, c


# ----------------------------------------------------------------------------- SO(3)

def hat(w: Array) -> Array:
    """Skew-symmetric matrix: hat(w) @ v == cross(w, v).  w: [..., 3] -> [..., 3, 3]."""
    w = jnp.asarray(w)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1),
                      jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


def vee(W: Array) -> Array:
    """Inverse of :func:`hat` (antisymmetric part).  W: [..., 3, 3] -> [..., 3]."""
    W = jnp.asarray(W)
    return 0.5 * jnp.stack([W[..., 2, 1] - W[..., 1, 2],
                            W[..., 0, 2] - W[..., 2, 0],
                            W[..., 1, 0] - W[..., 0, 1]], -1)


def _eye_like(x: Array) -> Array:
    return jnp.broadcast_to(jnp.eye(3, dtype=x.dtype), x.shape[:-1] + (3, 3))


def _poly_hat(phi: Array, c0: Array | float, c1: Array, c2: Array) -> Array:
    """c0 I + c1 K + c2 K^2 with K = hat(phi), coefficients broadcast over [...]."""
    K = hat(phi)
    return (c0 * _eye_like(phi) + c1[..., None, None] * K + c2[..., None, None] * (K @ K))


def so3_exp(phi: Array) -> Array:
    """Rotation matrix of a rotation vector (Rodrigues).  phi: [..., 3] rad -> [..., 3, 3].

    Exact gradients everywhere, including phi = 0.
    """
    phi = jnp.asarray(phi)
    a, b = _exp_coeffs(jnp.sum(phi * phi, -1))
    return _poly_hat(phi, 1.0, a, b)


def so3_left_jacobian(phi: Array) -> Array:
    """J_l(phi) = int_0^1 Exp(s phi) ds.  phi: [..., 3] -> [..., 3, 3].

    Satisfies Exp(phi + d) ~= Exp(J_l(phi) d) Exp(phi) for small d.
    """
    phi = jnp.asarray(phi)
    b, c = _jl_coeffs(jnp.sum(phi * phi, -1))
    return _poly_hat(phi, 1.0, b, c)


def so3_right_jacobian(phi: Array) -> Array:
    """J_r(phi) = J_l(-phi): Exp(phi + d) ~= Exp(phi) Exp(J_r(phi) d).  [..., 3] -> [..., 3, 3]."""
    return so3_left_jacobian(-jnp.asarray(phi))


def rotmat_to_quat(R: Array, order: QuatOrder) -> Array:
    """Unit quaternion of a rotation matrix (Shepperd's method), with w >= 0.

    R: [..., 3, 3] -> q: [..., 4] in the given component `order` ("xyzw" or "wxyz").
    Stable for every rotation, including 180 degree turns.
    """
    R = jnp.asarray(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    # Four candidate formulas; each is well conditioned where its pivot is the largest.
    pivots = jnp.stack([tr, r00, r11, r22], -1)
    k = jnp.argmax(pivots, -1)
    s0 = jnp.sqrt(jnp.maximum(1 + tr, 1e-12)) * 2          # s = 4w
    s1 = jnp.sqrt(jnp.maximum(1 + r00 - r11 - r22, 1e-12)) * 2  # s = 4x
    s2 = jnp.sqrt(jnp.maximum(1 - r00 + r11 - r22, 1e-12)) * 2  # s = 4y
    s3 = jnp.sqrt(jnp.maximum(1 - r00 - r11 + r22, 1e-12)) * 2  # s = 4z
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    a21, a02, a10 = R[..., 2, 1] + R[..., 1, 2], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 0] + R[..., 0, 1]
    q0 = jnp.stack([s0 / 4, d21 / s0, d02 / s0, d10 / s0], -1)  # (w, x, y, z)
    q1 = jnp.stack([d21 / s1, s1 / 4, a10 / s1, a02 / s1], -1)
    q2 = jnp.stack([d02 / s2, a10 / s2, s2 / 4, a21 / s2], -1)
    q3 = jnp.stack([d10 / s3, a02 / s3, a21 / s3, s3 / 4], -1)
    cands = jnp.stack([q0, q1, q2, q3], -2)
    q = jnp.take_along_axis(cands, k[..., None, None], -2)[..., 0, :]
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0).astype(q.dtype)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q if order == "wxyz" else jnp.concatenate([q[..., 1:], q[..., :1]], -1)


def _to_wxyz(q: Array, order: QuatOrder) -> Array:
    if order == "wxyz":
        return q
    if order == "xyzw":
        return jnp.concatenate([q[..., 3:], q[..., :3]], -1)
    raise ValueError(f"order: expected 'xyzw' or 'wxyz', got {order!r}")


def quat_to_rotmat(q: Array, order: QuatOrder) -> Array:
    """Rotation matrix of a quaternion.  q: [..., 4] in `order` -> [..., 3, 3].

    q is normalised first (dataset files round to 4-6 digits). Eager calls reject a norm that
    is not ~1 (a sign of a wrong column order); under jit a zero quaternion gives the identity.
    """
    q = jnp.asarray(q)
    checks.check_shape("q", q, (..., 4))
    checks.check_finite("q", q)
    checks.check_unit_quaternion("q", q)
    w, x, y, z = jnp.moveaxis(_to_wxyz(q, order), -1, 0)
    n2 = w * w + x * x + y * y + z * z
    s = jnp.where(n2 > 0, 2.0 / jnp.where(n2 > 0, n2, 1.0), 0.0)
    return jnp.stack([
        jnp.stack([1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)], -1),
        jnp.stack([s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)], -1),
        jnp.stack([s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)], -1),
    ], -2)


def so3_log(R: Array) -> Array:
    """Rotation vector of a rotation matrix.  R: [..., 3, 3] -> phi: [..., 3], |phi| <= pi.

    Goes through the quaternion (Shepperd) so it is accurate near 0 and near pi, where the
    textbook arccos formula loses the axis; gradients are finite at the identity.
    """
    q = rotmat_to_quat(R, "wxyz")
    w, v = q[..., 0], q[..., 1:]
    s2 = jnp.sum(v * v, -1)
    # phi = 2 atan2(|v|, w) v / |v|. atan2 has no cancellation, so the closed form is accurate
    # down to tiny |v|; only |v| -> 0 itself (0/0 and its gradient) needs the series
    # 2 atan2(s, w) / s = (2/w)(1 - x^2/3 + x^4/5), x = s/w (w >= 1/sqrt(2) there).
    small = s2 < 1e-8
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    w_s = jnp.where(small, w, 1.0)  # keeps the unused branch finite (and its gradient)
    x2 = s2 / (w_s * w_s)
    f_series = 2.0 / w_s * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    f = jnp.where(small, f_series, 2.0 * jnp.arctan2(s, w) / s)
    return f[..., None] * v


def rotation_angle(R: Array) -> Array:
    """Angle (rad) of a rotation matrix, in [0, pi].  R: [..., 3, 3] -> [...]."""
    q = rotmat_to_quat(R, "wxyz")
    s2 = jnp.sum(q[..., 1:] ** 2, -1)
    s = jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0)  # gradient-safe |v|
    return 2.0 * jnp.arctan2(s, jnp.abs(q[..., 0]))


# ----------------------------------------------------------------------------- SE(3)

def se3(R: Array, t: Array) -> Array:
    """4x4 matrix from a rotation [..., 3, 3] and a translation [..., 3]."""
    R, t = jnp.asarray(R), jnp.asarray(t)
    top = jnp.concatenate([R, t[..., :, None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], R.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def se3_inverse(T: Array) -> Array:
    """Inverse of an SE(3) matrix [..., 4, 4] (uses R^T, not a general inverse)."""
    T = jnp.asarray(T)
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    return se3(Rt, -jnp.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def se3_compose(T2: Array, T1: Array) -> Array:
    """Apply T1 then T2: ``se3_compose(T_BC, T_AB) == T_AC``.  [..., 4, 4] each."""
    return jnp.asarray(T2) @ jnp.asarray(T1)


def se3_apply(T: Array, X: Array) -> Array:
    """Transform points.  T: [..., 4, 4], X: [..., N, 3] -> [..., N, 3]  (R X + t)."""
    T, X = jnp.asarray(T), jnp.asarray(X)
    return jnp.einsum("...ij,...nj->...ni", T[..., :3, :3], X) + T[..., None, :3, 3]


def relative_pose_from_world(pose_A: Array, pose_B: Array) -> Array:
    """T_AB (maps camera-A points into camera B) from two camera-to-world poses [..., 4, 4]."""
    return se3_inverse(pose_B) @ jnp.asarray(pose_A)


def pose_error(T_est: Array, T_gt: Array) -> tuple[Array, Array]:
    """Rotation error (deg) and translation error (same unit as t) between two SE(3) [..., 4, 4].

    e_R = angle(R_est^T R_gt), e_t = |t_est - t_gt|: the pair filter of the training recipe.
    """
    T_est, T_gt = jnp.asarray(T_est), jnp.asarray(T_gt)
    dR = jnp.swapaxes(T_est[..., :3, :3], -1, -2) @ T_gt[..., :3, :3]
    e_R = jnp.rad2deg(rotation_angle(dR))
    e_t = jnp.linalg.norm(T_est[..., :3, 3] - T_gt[..., :3, 3], axis=-1)
    return e_R, e_t


# ----------------------------------------------------------------------------- pinhole camera

def project(K: Array, X: Array, min_depth: float = 1e-6) -> tuple[Array, Array]:
    """Project camera-frame points to pixels.

    Args:
      K: [..., 3, 3] intrinsics.
      X: [..., N, 3] points in the camera frame (metres).
      min_depth: points with z <= min_depth are "behind" the camera.

    Returns:
      uv: [..., N, 2] pixels (finite everywhere; meaningless where not `in_front`).
      in_front: [..., N] bool, z > min_depth.
    """
    K, X = jnp.asarray(K), jnp.asarray(X)
    z = X[..., 2]
    in_front = z > min_depth
    z_safe = jnp.where(in_front, z, 1.0)
    x, y = X[..., 0] / z_safe, X[..., 1] / z_safe
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    skew = K[..., 0, 1, None]
    uv = jnp.stack([fx * x + skew * y + cx, fy * y + cy], -1)
    return uv, in_front


def backproject(K: Array, uv: Array, z: Array) -> Array:
    """Pixels with z-depth to camera-frame points.

    K: [..., 3, 3]; uv: [..., N, 2] pixels; z: [..., N] metres -> X: [..., N, 3].
    """
    K, uv, z = jnp.asarray(K), jnp.asarray(uv), jnp.asarray(z)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    skew = K[..., 0, 1, None]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return jnp.stack([x * z, y * z, z], -1)


def sample_depth(depth: Array, kpts: Array, mode: DepthMode = "bilinear",
                 max_rel_diff: float = 0.05) -> tuple[Array, Array]:
    """Depth at sub-pixel keypoints, never mixing valid and invalid pixels.

    Args:
      depth: [H, W] z-depth in metres; 0 (or any value <= 0 / non-finite) marks invalid.
      kpts: [N, 2] pixels (u, v), pixel centres at integer coordinates.
      mode: "nearest" rounds to the closest pixel. "bilinear" interpolates the 4 neighbours
        when all are valid and agree to `max_rel_diff` (so no flying depth is invented across
        a depth edge) and falls back to the nearest pixel otherwise.
      max_rel_diff: (max - min) / min of the 4 neighbours above which bilinear is not used.

    Returns:
      z: [N] depth in metres, 0 where invalid.
      valid: [N] bool; False outside the image or on invalid depth.
    """
    depth, kpts = jnp.asarray(depth), jnp.asarray(kpts)
    if mode not in ("nearest", "bilinear"):
        raise ValueError(f"mode: expected 'nearest' or 'bilinear', got {mode!r}")
    H, W = depth.shape
    d = jnp.where(jnp.isfinite(depth) & (depth > 0), depth, 0.0)
    u, v = kpts[..., 0], kpts[..., 1]
    inside = (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5) & jnp.isfinite(u) & jnp.isfinite(v)

    def at(ui, vi):
        return d[jnp.clip(vi, 0, H - 1), jnp.clip(ui, 0, W - 1)]

    un = jnp.round(jnp.where(inside, u, 0.0)).astype(jnp.int32)
    vn = jnp.round(jnp.where(inside, v, 0.0)).astype(jnp.int32)
    z_near = at(un, vn)
    if mode == "nearest":
        z = z_near
    else:
        uc = jnp.clip(jnp.where(inside, u, 0.0), 0, W - 1)
        vc = jnp.clip(jnp.where(inside, v, 0.0), 0, H - 1)
        u0 = jnp.clip(jnp.floor(uc).astype(jnp.int32), 0, max(W - 2, 0))
        v0 = jnp.clip(jnp.floor(vc).astype(jnp.int32), 0, max(H - 2, 0))
        du, dv = uc - u0, vc - v0
        n00, n01 = at(u0, v0), at(u0 + 1, v0)
        n10, n11 = at(u0, v0 + 1), at(u0 + 1, v0 + 1)
        nb = jnp.stack([n00, n01, n10, n11], -1)
        lo, hi = nb.min(-1), nb.max(-1)
        smooth = (lo > 0) & (hi - lo <= max_rel_diff * lo)
        z_bil = (n00 * (1 - du) * (1 - dv) + n01 * du * (1 - dv)
                 + n10 * (1 - du) * dv + n11 * du * dv)
        z = jnp.where(smooth, z_bil, z_near)
    valid = inside & (z > 0)
    return jnp.where(valid, z, 0.0), valid


def warp_points_with_depth(kpts_A: Array, z_A: Array, K_A: Array, K_B: Array, T_AB: Array,
                           min_depth: float = 1e-6) -> tuple[Array, Array, Array]:
    """Warp keypoints of A with their depths into B.

    Args:
      kpts_A: [..., N, 2] pixels in A.   z_A: [..., N] z-depth in metres (<= 0: invalid).
      K_A, K_B: [..., 3, 3].   T_AB: [..., 4, 4] maps A-frame points into B's frame.

    Returns:
      kpts_AB: [..., N, 2] pixels in B (finite; equal to kpts_A where invalid).
      z_B: [..., N] depth of the warped points in B (metres).
      valid: [..., N] bool, False for invalid depth or a point behind camera B.
    """
    kpts_A, z_A = jnp.asarray(kpts_A), jnp.asarray(z_A)
    ok_A = jnp.isfinite(z_A) & (z_A > 0)
    X_A = backproject(K_A, kpts_A, jnp.where(ok_A, z_A, 1.0))
    X_B = se3_apply(T_AB, X_A)
    uv, in_front = project(K_B, X_B, min_depth)
    valid = ok_A & in_front & jnp.all(jnp.isfinite(uv), -1)
    kpts_AB = jnp.where(valid[..., None], uv, kpts_A)
    return kpts_AB, jnp.where(valid, X_B[..., 2], 0.0), valid


def warp_points(kpts_A: Array, depth_A: Array, K_A: Array, K_B: Array, T_AB: Array,
                depth_mode: DepthMode = "bilinear", min_depth: float = 1e-6) -> tuple[Array, Array]:
    """Warp keypoints of image A into image B with A's depth map and the motion T_AB.

    p_AB = pi(K_B (T_AB * pi^-1(p_A, D_A(p_A)))), the spatial prior's warp.

    Args:
      kpts_A: [N, 2] pixels in A.   depth_A: [H_A, W_A] z-depth in metres, 0 = invalid.
      K_A, K_B: [3, 3] intrinsics.   T_AB: [4, 4], X_B = R X_A + t.
      depth_mode: see :func:`sample_depth`.

    Returns:
      kpts_AB: [N, 2] warped pixels in B (finite; equal to kpts_A where invalid).
      valid: [N] bool; False where A's depth is invalid or the point lands behind camera B.
      Points that land outside image B stay valid: they are still a statement about where
      the keypoint went.
    """
    checks.check_shape("kpts_A", kpts_A, ("N", 2))
    checks.check_depth("depth_A", depth_A)
    checks.check_intrinsics("K_A", K_A)
    checks.check_intrinsics("K_B", K_B)
    checks.check_pose("T_AB", T_AB)
    checks.check_finite("kpts_A", kpts_A)
    z, ok = sample_depth(depth_A, kpts_A, depth_mode)
    kpts_AB, _, valid = warp_points_with_depth(kpts_A, jnp.where(ok, z, 0.0), K_A, K_B, T_AB, min_depth)
    return kpts_AB, valid


def warp_points_homography(kpts_A: Array, H_AB: Array, eps: float = 1e-9) -> tuple[Array, Array]:
    """Warp pixels with a homography: p_B ~ H_AB [p_A, 1].

    kpts_A: [..., N, 2]; H_AB: [..., 3, 3] -> (kpts_AB [..., N, 2], valid [..., N]); a point is
    invalid when it maps to (or beyond) the line at infinity (w <= eps after scaling H to a
    positive determinant: H and -H are the same map, and a plane seen by both cameras gives
    det > 0 in that scaling).
    """
    kpts_A, H_AB = jnp.asarray(kpts_A), jnp.asarray(H_AB)
    ph = jnp.concatenate([kpts_A, jnp.ones_like(kpts_A[..., :1])], -1)
    q = jnp.einsum("...ij,...nj->...ni", H_AB, ph)
    sign = jnp.where(jnp.linalg.det(H_AB) < 0, -1.0, 1.0).astype(q.dtype)
    w = q[..., 2] * sign[..., None]
    q = q * sign[..., None, None]
    valid = w > eps
    w_safe = jnp.where(valid, w, 1.0)
    uv = q[..., :2] / w_safe[..., None]
    valid = valid & jnp.all(jnp.isfinite(uv), -1)
    return jnp.where(valid[..., None], uv, kpts_A), valid


def fundamental_matrix(K_A: Array, K_B: Array, T_AB: Array) -> Array:
    """F with p_B^T F p_A = 0 for corresponding pixels (homogeneous).  [..., 3, 3].

    F = K_B^-T [t]x R K_A^-1 for T_AB = (R, t).
    """
    K_A, K_B, T_AB = jnp.asarray(K_A), jnp.asarray(K_B), jnp.asarray(T_AB)
    E = hat(T_AB[..., :3, 3]) @ T_AB[..., :3, :3]
    return jnp.swapaxes(jnp.linalg.inv(K_B), -1, -2) @ E @ jnp.linalg.inv(K_A)


# ----------------------------------------------------------------------------- evaluation geometry (NumPy)

def corner_error(H_est: np.ndarray, H_gt: np.ndarray, size0: tuple[int, int]) -> float:
    """Mean distance (px) of image 0's four corners mapped by H_est and H_gt (NumPy, float64);
    size0 = (H, W)."""
    h, w = size0
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], np.float64)

    def warp(H):
        q = corners @ np.asarray(H, np.float64).T
        return q[:, :2] / q[:, 2:]

    return float(np.mean(np.linalg.norm(warp(H_est) - warp(H_gt), axis=1)))


def overlap_fraction(depth_a, depth_b, K_a, K_b, T_ab, step=8, max_rel=0.05) -> float:
    """Fraction of A's valid grid pixels visible in B (in front, inside, consistent depth).

    NumPy (float64): the number of valid pixels changes per frame, and eager JAX would compile
    every op anew for each count (seconds per pair)."""
    H, W = depth_a.shape
    vv, uu = np.mgrid[step // 2:H:step, step // 2:W:step]
    z = depth_a[vv.ravel(), uu.ravel()].astype(np.float64)
    ok = z > 0
    if not ok.any():
        return 0.0
    K_a, K_b, T_ab = (np.asarray(x, np.float64) for x in (K_a, K_b, T_ab))
    u, v, z = uu.ravel()[ok], vv.ravel()[ok], z[ok]
    X = np.stack([(u - K_a[0, 2]) / K_a[0, 0] * z, (v - K_a[1, 2]) / K_a[1, 1] * z, z], 1)
    Xb = X @ T_ab[:3, :3].T + T_ab[:3, 3]
    zb = Xb[:, 2]
    front = zb > 1e-6
    zs = np.where(front, zb, 1.0)
    ub = K_b[0, 0] * Xb[:, 0] / zs + K_b[0, 2]
    vb = K_b[1, 1] * Xb[:, 1] / zs + K_b[1, 2]
    Hb, Wb = depth_b.shape
    ui, vi = np.round(ub).astype(np.int64), np.round(vb).astype(np.int64)
    inside = front & (ui >= 0) & (ui < Wb) & (vi >= 0) & (vi < Hb)
    db = np.zeros_like(zb)
    db[inside] = depth_b[vi[inside], ui[inside]]
    vis = inside & (db > 0) & (np.abs(zb - db) <= max_rel * db)
    return float(vis.sum() / ok.sum())


def overlap_score(depth_a, depth_b, K_a, K_b, T_ab, step=8, max_rel=0.05) -> float:
    """min(overlap A->B, overlap B->A)."""
    return min(overlap_fraction(depth_a, depth_b, K_a, K_b, T_ab, step, max_rel),
               overlap_fraction(depth_b, depth_a, K_b, K_a, np.linalg.inv(T_ab), step, max_rel))
