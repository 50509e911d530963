"""How uncertain a prediction is: the motion's covariance propagated to each keypoint.

A prior is only as good as the motion estimate behind it. With an IMU the estimate comes with
a covariance (:func:`jaxglue.imu.preintegrate_with_covariance`); propagated through the warp,
it gives every predicted keypoint its own 2x2 covariance: points far from the image centre
move more under a rotation error, near points more under a translation error, points with a
poor depth along their epipolar direction. The matcher then uses a Mahalanobis distance per
keypoint (a :class:`jaxglue.prior.Prior` ``metric_*`` row), so a precise prior gives a sharp
bias and a poor one a wide bias.

Conventions:

* pose covariance: [6, 6] over (dtheta, dt), dtheta the rotation vector (radians) of an error
  applied on the left and dt the translation error (metres), i.e. the estimate is
  T_AB' = (exp(dtheta) R_AB, t_AB + dt) -- the error :func:`jaxglue.data.motion.pose_with_error`
  draws. B's rows (A's keypoints predicted from B) use the same error through T_BA = T_AB'^-1.
* depth: a relative standard deviation (``depth_std_rel`` * z) per keypoint.
* keypoint localisation: an isotropic ``keypoint_std_px`` (> 0, which also keeps every
  covariance positive definite).
* the metric: M_i with |M_i d|^2 = c * d^T S_i^-1 d, S_i the covariance in normalised
  coordinates (x = u / W, y = v / H) and c = :data:`METRIC_SCALE`. The identity metric (a point
  prior) is then the same as an isotropic covariance of std sqrt(c) (2 % of the image side,
  12.8 px in a 640-px image): a model trained with covariances reads a point prior as that.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxglue.geometry import backproject, fundamental_matrix, project, se3, se3_inverse, so3_exp

Array = jax.Array

# c of the module docstring: the covariance (normalised units^2) the identity metric stands for
METRIC_SCALE = 0.02 ** 2


def pose_covariance(rot_std_deg: float, trans_std_m: float) -> np.ndarray:
    """[6, 6] diagonal pose covariance: per-axis std of the rotation error (degrees) and of the
    translation error (metres), in the convention of the module docstring."""
    if not (np.isfinite(rot_std_deg) and rot_std_deg >= 0):
        raise ValueError(f"rot_std_deg: expected a finite number >= 0, got {rot_std_deg!r}")
    if not (np.isfinite(trans_std_m) and trans_std_m >= 0):
        raise ValueError(f"trans_std_m: expected a finite number >= 0, got {trans_std_m!r}")
    return np.diag([np.radians(rot_std_deg) ** 2] * 3 + [trans_std_m ** 2] * 3).astype(np.float32)


def pose_covariance_for_error(rot_deg: float, trans_m: float) -> np.ndarray:
    """The isotropic pose covariance whose RMS error is `rot_deg` degrees and `trans_m` metres
    (per-axis std = magnitude / sqrt(3)): the covariance that states an error of that size."""
    return pose_covariance(rot_deg / np.sqrt(3.0), trans_m / np.sqrt(3.0))


def perturb_pose(T_AB: Array, delta: Array) -> Array:
    """T_AB with the error delta = (dtheta [3] rad, dt [3] m): (exp(dtheta) R, t + dt)."""
    T_AB, delta = jnp.asarray(T_AB), jnp.asarray(delta)
    return se3(so3_exp(delta[:3]) @ T_AB[:3, :3], T_AB[:3, 3] + delta[3:])


def _warp_one(uv: Array, z: Array, K_A: Array, K_B: Array, T: Array) -> Array:
    """One pixel [2] with depth z (scalar) warped by T into B: [2] pixels."""
    X_B = T[:3, :3] @ backproject(K_A, uv[None], z[None])[0] + T[:3, 3]
    return project(K_B, X_B[None])[0][0]


def warp_jacobians(kpts_A: Array, z_A: Array, K_A: Array, K_B: Array, T_AB: Array,
                   inverse: bool = False) -> tuple[Array, Array]:
    """Jacobians of the warped pixel positions.

    Args:
      kpts_A: [N, 2] pixels, z_A: [N] z-depth (metres, > 0 where used).
      K_A, K_B: [3, 3]; T_AB: [4, 4] the motion estimate (X_B = R X_A + t).
      inverse: warp with T_AB^-1 instead (B's keypoints into A), the error still being that of
        T_AB (module docstring).

    Returns:
      J_pose: [N, 2, 6] d(pixel) / d(dtheta, dt) at the estimate (pixels per rad, per metre).
      J_z: [N, 2] d(pixel) / dz (pixels per metre).
    """
    chex.assert_shape(kpts_A, (None, 2))
    chex.assert_shape(z_A, (kpts_A.shape[0],))

    def warp(delta, uv, z):
        T = perturb_pose(T_AB, delta)
        return _warp_one(uv, z, K_A, K_B, se3_inverse(T) if inverse else T)

    zero = jnp.zeros(6, kpts_A.dtype)
    z_safe = jnp.where(z_A > 0, z_A, 1.0)
    # one forward-mode pass for both Jacobians (7 tangents), not two warps
    J_pose, J_z = jax.vmap(jax.jacfwd(warp, argnums=(0, 2)), (None, 0, 0))(zero, kpts_A, z_safe)
    return J_pose, J_z


def predicted_covariance(kpts_A: Array, z_A: Array, K_A: Array, K_B: Array, T_AB: Array, pose_cov: Array,
                         depth_std_rel: float = 0.01, keypoint_std_px: float = 1.0,
                         inverse: bool = False) -> Array:
    """[N, 2, 2] covariance (pixels^2) of each keypoint's predicted position in the other image:
    J_pose C J_pose^T + (depth_std_rel z)^2 J_z J_z^T + keypoint_std_px^2 I (first order).

    pose_cov: [6, 6] covariance of the motion's error (module docstring); the other arguments
    as in :func:`warp_jacobians`. Rows with z <= 0 get a finite (meaningless) covariance: the
    prior marks them uninformative anyway."""
    chex.assert_shape(pose_cov, (6, 6))
    J_pose, J_z = warp_jacobians(kpts_A, z_A, K_A, K_B, T_AB, inverse)
    cov = jnp.einsum("nij,jk,nlk->nil", J_pose, pose_cov, J_pose)
    s_z = depth_std_rel * jnp.where(z_A > 0, z_A, 1.0)
    cov = cov + (s_z ** 2)[:, None, None] * J_z[:, :, None] * J_z[:, None, :]
    return cov + (keypoint_std_px ** 2) * jnp.eye(2, dtype=cov.dtype)


def _line_normalised(uv: Array, K_A: Array, K_B: Array, T: Array, wh: Array) -> Array:
    """[3] epipolar line (a, b, c) in B's normalised coordinates of pixel uv [2] of A, scaled
    to a unit normal (a^2 + b^2 = 1, c the signed offset)."""
    F = fundamental_matrix(K_A, K_B, T)
    ln = F @ jnp.concatenate([uv, jnp.ones((1,), uv.dtype)])
    ln = ln * jnp.concatenate([wh, jnp.ones((1,), uv.dtype)])
    return ln / jnp.sqrt(jnp.maximum(jnp.sum(ln[:2] ** 2), jnp.finfo(uv.dtype).tiny))


def epipolar_line_std(kpts_A: Array, K_A: Array, K_B: Array, T_AB: Array, pose_cov: Array, size_B,
                      keypoint_std_px: float = 1.0, inverse: bool = False) -> Array:
    """[N] standard deviation (B's normalised units) of each keypoint's epipolar band in B.

    The band is measured where the line passes closest to B's image centre (its ``pred`` in
    :func:`jaxglue.prior.epipolar_lines`): the signed distance of that point to the line of the
    perturbed motion, to first order, for the motion error `pose_cov` (module convention) and
    the keypoint's own localisation error in A (``keypoint_std_px``, isotropic), plus B's
    keypoint localisation across the line. Where the line pivots about the epipole, points
    far from the image centre along the line move more than this; the band is a per-line
    width, not per point.

    kpts_A: [N, 2] pixels; K_A, K_B: [3, 3]; T_AB: [4, 4]; size_B: (H, W); inverse: the lines
    of B's keypoints in A under T_AB^-1, the error still that of T_AB.
    """
    chex.assert_shape(kpts_A, (None, 2))
    chex.assert_shape(pose_cov, (6, 6))
    dtype = kpts_A.dtype
    wh = jnp.asarray(size_B, dtype)[::-1]
    centre = jnp.full((2,), 0.5, dtype)

    def line(delta, uv):
        T = perturb_pose(T_AB, delta)
        return _line_normalised(uv, K_A, K_B, se3_inverse(T) if inverse else T, wh)

    def dist(delta, uv, foot):   # signed distance of the nominal foot point to the perturbed line
        ln = line(delta, uv)
        return ln[:2] @ foot + ln[2]

    zero = jnp.zeros(6, dtype)
    ln0 = jax.vmap(lambda uv: line(zero, uv))(kpts_A)
    foot = centre[None] - (ln0[:, :2] @ centre + ln0[:, 2])[:, None] * ln0[:, :2]     # [N, 2]
    J_pose, J_uv = jax.vmap(jax.jacfwd(dist, argnums=(0, 1)), (None, 0, 0))(zero, kpts_A, foot)
    var = jnp.einsum("ni,ij,nj->n", J_pose, pose_cov, J_pose) + keypoint_std_px ** 2 * jnp.sum(J_uv ** 2, -1)
    var = var + keypoint_std_px ** 2 * jnp.sum((ln0[:, :2] / wh) ** 2, -1)   # B's keypoint across the line
    return jnp.sqrt(var)


def covariance_metric(cov_px: Array, size) -> Array:
    """[N, 2, 2] pixel covariances -> [N, 2, 2] prior metrics M (rows of ``Prior.metric_*``)
    with |M d|^2 = METRIC_SCALE * d^T S^-1 d for d in normalised coordinates of an image of
    size (H, W), S the covariance in those coordinates.

    M = sqrt(c) L^-1 with S = L L^T (Cholesky, closed form for 2x2)."""
    chex.assert_shape(cov_px, (None, 2, 2))
    size = jnp.asarray(size, cov_px.dtype)
    scale = jnp.stack([1.0 / size[1], 1.0 / size[0]])            # (1 / W, 1 / H)
    S = cov_px * scale[None, :, None] * scale[None, None, :]
    a = jnp.sqrt(jnp.maximum(S[:, 0, 0], 1e-20))
    b = S[:, 1, 0] / a
    c = jnp.sqrt(jnp.maximum(S[:, 1, 1] - b * b, 1e-20))
    zero = jnp.zeros_like(a)
    # L = [[a, 0], [b, c]]  ->  L^-1 = [[1/a, 0], [-b/(a c), 1/c]]
    Linv = jnp.stack([jnp.stack([1.0 / a, zero], -1), jnp.stack([-b / (a * c), 1.0 / c], -1)], -2)
    return jnp.sqrt(METRIC_SCALE) * Linv


def check_pose_covariance(name: str, cov) -> None:
    """ValueError naming `name` unless `cov` is a finite, symmetric, positive semi-definite
    [6, 6] matrix (concrete values only; traced ones are taken as given)."""
    from jaxglue import checks
    if not checks.is_concrete(cov):
        return
    c = np.asarray(cov, np.float64)
    if c.shape != (6, 6):
        raise ValueError(f"{name}: expected a [6, 6] covariance over (rotation vector rad, translation m), "
                         f"got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name}: contains NaN or inf")
    if not np.allclose(c, c.T, rtol=1e-5, atol=1e-12 + 1e-6 * np.abs(c).max()):
        raise ValueError(f"{name}: expected a symmetric matrix")
    if np.linalg.eigvalsh(c).min() < -1e-6 * max(np.abs(c).max(), 1e-30):
        raise ValueError(f"{name}: expected a positive semi-definite matrix (an eigenvalue is negative)")
