"""IMU preintegration between two camera frames, and the relative camera pose it predicts.

Measurement model (body = IMU frame B, world frame W, gravity g_W, e.g. (0, 0, -9.81) m/s^2 in
a z-up world)::

    gyro_k  = omega_B(t_k) + b_g + noise           [rad/s]
    accel_k = R_WB(t_k)^T (a_W(t_k) - g_W) + b_a + noise   [m/s^2]   (specific force)

The preintegrated quantities over [t_i, t_j] do not depend on the state at t_i
(Forster et al., TRO 2017)::

    dR = R_i^T R_j
    dv = R_i^T (v_j - v_i - g_W dt)
    dp = R_i^T (p_j - p_i - v_i dt - 1/2 g_W dt^2)

Integrators (``method``), all with the same step signature and all run by one ``lax.scan``:

* ``"euler"``: Forster's discrete scheme; acceleration constant in the frame-i (world) frame
  over a step, angular velocity constant in the body frame. First order.
* ``"midpoint"``: VINS-Mono's midpoint rule. Second order.
* ``"sls"`` (default): the switched-linear-system closed form (Henawy et al., ITSC 2019):
  body-frame omega and a constant over each step, integrated exactly
  (``X_{k+1} = X_k expm(Xi_k dt)`` on the 5x5 SE_2(3)-like state) with the interval means of
  the two samples held constant. Second order, exact for piecewise-constant body inputs.
* ``"sls_left"``: the same closed form holding the left sample; first order.
* ``"sls_foh"``: first-order hold (inputs linear in time inside a step, second-order Magnus
  for the rotation); derived for jaxglue, not from the paper. Second order, smallest error.

Padding: sample arrays are padded to a bucket size; a boolean ``mask`` marks the valid prefix.
Steps into a padded sample get ``dt = 0``, which every scheme turns into the identity, so one
compiled function serves every sample count up to the bucket size.

Timestamps: only differences are used, but in float32 absolute Unix times (~1.3e9 s) have a
resolution of ~100 s. Pass times relative to the window start (:func:`imu_window` does).
"""

from __future__ import annotations

from functools import partial
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import checks
from jaxglue.geometry import (hat, safe_angle, se3, se3_inverse, series, so3_exp,
                              so3_left_jacobian, so3_log)

Array = jax.Array
Method = Literal["euler", "midpoint", "sls", "sls_left", "sls_foh"]
METHODS: tuple[str, ...] = ("euler", "midpoint", "sls", "sls_left", "sls_foh")
IMU_BUCKETS: tuple[int, ...] = (8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192)
MIN_STEP = 1e-5  # s: imu_window drops samples this close to the window ends


class Preintegrated(NamedTuple):
    """Preintegrated IMU deltas over [t_i, t_j] (a pytree; leading batch dims allowed).

    dR: [..., 3, 3] rotation of body j in body i.   dv: [..., 3] m/s.   dp: [..., 3] m.
    dt: [...] seconds.  Definitions in the module docstring.
    """

    dR: Array
    dv: Array
    dp: Array
    dt: Array


class ImuNoise(NamedTuple):
    """Continuous-time IMU noise densities (Kalibr / EuRoC ``sensor.yaml`` names)."""

    gyroscope_noise_density: float = 1.6968e-4      # rad / s / sqrt(Hz)
    accelerometer_noise_density: float = 2.0e-3     # m / s^2 / sqrt(Hz)
    gyroscope_random_walk: float = 1.9393e-5        # rad / s^2 / sqrt(Hz)
    accelerometer_random_walk: float = 3.0e-3       # m / s^3 / sqrt(Hz)


EUROC_NOISE = ImuNoise()  # ADIS16448 on the EuRoC MAV, a typical consumer MEMS IMU


class ImuWindow(NamedTuple):
    """IMU samples of one frame pair, padded to a bucket size (NumPy, host side).

    t: [S] seconds relative to the window start (t[0] = 0, t[n-1] = duration).
    gyro: [S, 3] rad/s.  accel: [S, 3] m/s^2.  mask: [S] bool, True for the n valid samples.
    """

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    mask: np.ndarray


# ----------------------------------------------------------------------------- kernels

# Taylor coefficients in theta^2 (5 terms each), see small_angle_threshold().
_G2_K2 = (1 / 12, -1 / 360, 1 / 20160, -1 / 1814400, 1 / 239500800)   # (t^2 + 2cos t - 2)/t^4
_G3_K1 = (1 / 4, -1 / 120, 1 / 6720, -1 / 604800, 1 / 79833600)       # 6(t^2/2 - 1 + cos t)/t^4
_G3_K2 = (1 / 20, -1 / 840, 1 / 60480, -1 / 6652800, 1 / 1037836800)  # 1/t^2 - 6(t - sin t)/t^5
_T_MINUS_SIN_OVER_T3 = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800)


def _poly(phi: Array, c1: Array, c2: Array) -> Array:
    K = hat(phi)
    return jnp.eye(3, dtype=phi.dtype) + c1[..., None, None] * K + c2[..., None, None] * (K @ K)


def gamma2(phi: Array) -> Array:
    """Gamma_2(phi) = (2/d^2) int_0^d int_0^s Exp(r w) dr ds with phi = w d.  [..., 3] -> [..., 3, 3].

    (d^2/2) Gamma_2(w d) = int_0^d (d - r) Exp(r w) dr, the position kernel of the SLS step.
    """
    phi = jnp.asarray(phi)
    th2 = jnp.sum(phi * phi, -1)
    t, small = safe_angle(th2)
    c = jnp.where(small, series(th2, _T_MINUS_SIN_OVER_T3), (t - jnp.sin(t)) / t**3)
    e = jnp.where(small, series(th2, _G2_K2), (t * t + 2 * jnp.cos(t) - 2) / t**4)
    return _poly(phi, 2 * c, e)


def gamma3(phi: Array) -> Array:
    """Gamma_3(phi) = (6/d^3) int int int Exp (triple integral), phi = w d.  [..., 3] -> [..., 3, 3].

    Used by the first-order-hold step: d^3 (Gamma_2/2 - Gamma_3/3) = int_0^d (d - r) r Exp(r w) dr.
    """
    phi = jnp.asarray(phi)
    th2 = jnp.sum(phi * phi, -1)
    t, small = safe_angle(th2)
    f = jnp.where(small, series(th2, _G3_K1), 6 * (t * t / 2 - 1 + jnp.cos(t)) / t**4)
    g = jnp.where(small, series(th2, _G3_K2), 1 / (t * t) - 6 * (t - jnp.sin(t)) / t**5)
    return _poly(phi, f, g)


# ----------------------------------------------------------------------------- steps

class _StepInput(NamedTuple):
    dt: Array   # [] step length (0 for padding)
    w0: Array   # [3] bias-corrected gyro at t_k
    a0: Array   # [3] bias-corrected accel at t_k
    w1: Array   # [3] at t_{k+1}
    a1: Array   # [3] at t_{k+1}


def _step(s: Preintegrated, x: _StepInput, method: str) -> Preintegrated:
    """One integration step over [t_k, t_{k+1}] (the identity when x.dt == 0)."""
    d = x.dt
    if method == "euler":
        acc = s.dR @ x.a0
        return Preintegrated(s.dR @ so3_exp(x.w0 * d), s.dv + acc * d,
                             s.dp + s.dv * d + 0.5 * acc * d * d, s.dt + d)
    if method == "midpoint":
        dR1 = s.dR @ so3_exp(0.5 * (x.w0 + x.w1) * d)
        acc = 0.5 * (s.dR @ x.a0 + dR1 @ x.a1)
        return Preintegrated(dR1, s.dv + acc * d, s.dp + s.dv * d + 0.5 * acc * d * d, s.dt + d)
    if method in ("sls", "sls_left"):
        w, a = ((0.5 * (x.w0 + x.w1), 0.5 * (x.a0 + x.a1)) if method == "sls" else (x.w0, x.a0))
        phi = w * d
        dv = s.dR @ (so3_left_jacobian(phi) @ a) * d
        dp = s.dv * d + s.dR @ (gamma2(phi) @ a) * (0.5 * d * d)
        return Preintegrated(s.dR @ so3_exp(phi), s.dv + dv, s.dp + dp, s.dt + d)
    if method == "sls_foh":
        wm = 0.5 * (x.w0 + x.w1)
        phi_m = wm * d
        # second-order Magnus (coning) term for omega linear in time
        phi = phi_m + (d * d / 12.0) * jnp.cross(x.w0, x.w1)
        Jl, G2, G3 = so3_left_jacobian(phi_m), gamma2(phi_m), gamma3(phi_m)
        da = x.a1 - x.a0  # = jerk * d; kernels below carry one d less to avoid dividing by d
        dv = s.dR @ (Jl @ x.a0 * d + (Jl - 0.5 * G2) @ da * d)
        dp = s.dv * d + s.dR @ (G2 @ x.a0 * (0.5 * d * d) + (0.5 * G2 - G3 / 3.0) @ da * d * d)
        return Preintegrated(s.dR @ so3_exp(phi), s.dv + dv, s.dp + dp, s.dt + d)
    raise ValueError(f"method: expected one of {METHODS}, got {method!r}")


def _step_inputs(t, gyro, accel, mask, gyro_bias, accel_bias) -> _StepInput:
    w = gyro - gyro_bias
    a = accel - accel_bias
    dt = jnp.where(mask[1:], t[1:] - t[:-1], 0.0)
    return _StepInput(dt.astype(w.dtype), w[:-1], a[:-1], w[1:], a[1:])


def identity(dtype=jnp.float32) -> Preintegrated:
    """Preintegration over an empty interval."""
    z = jnp.zeros(3, dtype)
    return Preintegrated(jnp.eye(3, dtype=dtype), z, z, jnp.zeros((), dtype))


@partial(jax.jit, static_argnames=("method",))
def _preintegrate(t, gyro, accel, mask, gyro_bias, accel_bias, method):
    xs = _step_inputs(t, gyro, accel, mask, gyro_bias, accel_bias)
    out, _ = jax.lax.scan(lambda s, x: (_step(s, x, method), None), identity(gyro.dtype), xs)
    return out


def _noise_step(s: Preintegrated, x: _StepInput, method: str):
    """Jacobians A = d err'/d err and B = d err'/d noise of one step (err = [dphi, dv, dp])."""

    def err_after(xi, eta):
        pert = Preintegrated(s.dR @ so3_exp(xi[:3]), s.dv + xi[3:6], s.dp + xi[6:9], s.dt)
        noisy = x._replace(w0=x.w0 + eta[:3], w1=x.w1 + eta[:3], a0=x.a0 + eta[3:], a1=x.a1 + eta[3:])
        new, nom = _step(pert, noisy, method), _step(s, x, method)
        return jnp.concatenate([so3_log(nom.dR.T @ new.dR), new.dv - nom.dv, new.dp - nom.dp])

    z9, z6 = jnp.zeros(9, x.w0.dtype), jnp.zeros(6, x.w0.dtype)
    A = jax.jacfwd(err_after, argnums=0)(z9, z6)
    B = jax.jacfwd(err_after, argnums=1)(z9, z6)
    return A, B


@partial(jax.jit, static_argnames=("method",))
def _preintegrate_cov(t, gyro, accel, mask, gyro_bias, accel_bias, sigma_g, sigma_a, method):
    xs = _step_inputs(t, gyro, accel, mask, gyro_bias, accel_bias)
    dtype = gyro.dtype

    def body(carry, x):
        s, cov = carry
        A, B = _noise_step(s, x, method)
        # discrete white noise of a continuous density: variance sigma^2 / dt (0 on padding)
        inv_dt = jnp.where(x.dt > 0, 1.0 / jnp.where(x.dt > 0, x.dt, 1.0), 0.0)
        q = jnp.concatenate([jnp.full(3, sigma_g**2, dtype), jnp.full(3, sigma_a**2, dtype)]) * inv_dt
        cov = A @ cov @ A.T + (B * q) @ B.T
        return (_step(s, x, method), cov), None

    (out, cov), _ = jax.lax.scan(body, (identity(dtype), jnp.zeros((9, 9), dtype)), xs)
    return out, cov


# ----------------------------------------------------------------------------- public API

def _prepare(t, gyro, accel, mask, gyro_bias, accel_bias, method):
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    gyro, accel = jnp.asarray(gyro), jnp.asarray(accel)
    dims = checks.check_shape("gyro", gyro, ("M", 3))
    checks.check_shape("accel", accel, ("M", 3), dims)
    checks.check_shape("t", t, ("M",), dims)
    checks.check_floating("gyro", gyro)
    checks.check_floating("accel", accel)
    if dims["M"] < 2:
        raise ValueError(f"t: at least 2 IMU samples are needed to integrate, got {dims['M']}")
    dtype = gyro.dtype
    if (dtype == jnp.float32 and checks.is_concrete(t)
            and np.nanmax(np.abs(np.asarray(t, np.float64))) > 1e5):
        raise ValueError("t: absolute timestamps lose their precision in float32; "
                         "pass times relative to the first sample (see imu_window)")
    mask = jnp.ones(dims["M"], bool) if mask is None else jnp.asarray(mask)
    checks.check_shape("mask", mask, ("M",), dims)
    for name, v in (("t", t), ("gyro", gyro), ("accel", accel)):
        checks.check_finite(name, v)
    checks.check_prefix_mask("mask", mask)
    checks.check_increasing("t", t, mask)
    if checks.is_concrete(mask) and int(np.asarray(mask).sum()) < 2:
        raise ValueError("mask: fewer than 2 valid samples, the interval has zero length")
    gb = jnp.zeros(3, dtype) if gyro_bias is None else jnp.asarray(gyro_bias, dtype)
    ab = jnp.zeros(3, dtype) if accel_bias is None else jnp.asarray(accel_bias, dtype)
    checks.check_shape("gyro_bias", gb, (3,))
    checks.check_shape("accel_bias", ab, (3,))
    return jnp.asarray(t, dtype), gyro, accel, mask.astype(bool), gb, ab


def preintegrate(t: Array, gyro: Array, accel: Array, mask: Array | None = None,
                 gyro_bias: Array | None = None, accel_bias: Array | None = None,
                 method: Method = "sls") -> Preintegrated:
    """Preintegrate IMU samples over [t[0], t[n-1]] (n = number of valid samples).

    Args:
      t: [M] sample times in seconds (relative times; see the module docstring).
      gyro: [M, 3] angular velocity, rad/s, body frame.
      accel: [M, 3] specific force, m/s^2, body frame (gravity reaction included).
      mask: [M] bool, True for valid samples; must be a prefix (padding last). None = all.
      gyro_bias, accel_bias: [3] biases subtracted from the measurements (default 0).
      method: integrator, one of METHODS (see module docstring).

    Returns:
      Preintegrated(dR [3, 3], dv [3], dp [3], dt []), in the dtype of `gyro`.

    Raises (eager calls): ValueError for wrong shapes, NaN/inf, a non-prefix mask,
    non-increasing timestamps or fewer than two valid samples. Under jit those checks are
    skipped; padded steps have dt = 0 and leave the result unchanged.
    """
    args = _prepare(t, gyro, accel, mask, gyro_bias, accel_bias, method)
    return _preintegrate(*args, method=method)


def preintegrate_with_covariance(t: Array, gyro: Array, accel: Array,
                                 noise: ImuNoise = EUROC_NOISE, mask: Array | None = None,
                                 gyro_bias: Array | None = None, accel_bias: Array | None = None,
                                 method: Method = "sls") -> tuple[Preintegrated, Array]:
    """:func:`preintegrate` plus the 9x9 covariance of the preintegration error.

    The error state is [dphi, dv, dp] with dR_true = dR Exp(dphi) (right perturbation);
    white gyro/accel noise of the given continuous densities enters each step with variance
    sigma^2 / dt and is propagated with the step's exact linearisation (obtained with
    ``jax.jacfwd``; for "euler" this equals Forster et al.'s A and B matrices).
    Bias random walk is not included (the biases are treated as known for the interval).

    Returns:
      (Preintegrated, cov [9, 9]) with cov in (rad^2, (m/s)^2, m^2) blocks.
    """
    args = _prepare(t, gyro, accel, mask, gyro_bias, accel_bias, method)
    return _preintegrate_cov(*args, float(noise.gyroscope_noise_density),
                             float(noise.accelerometer_noise_density), method=method)


def compose(pre_ik: Preintegrated, pre_kj: Preintegrated) -> Preintegrated:
    """Preintegration over [t_i, t_j] from the two halves [t_i, t_k] and [t_k, t_j]."""
    return Preintegrated(pre_ik.dR @ pre_kj.dR,
                         pre_ik.dv + pre_ik.dR @ pre_kj.dv,
                         pre_ik.dp + pre_ik.dv * pre_kj.dt + pre_ik.dR @ pre_kj.dp,
                         pre_ik.dt + pre_kj.dt)


def propagate(R_i: Array, v_i: Array, p_i: Array, pre: Preintegrated, g_world: Array):
    """World-frame IMU state at t_j from the state at t_i and the preintegration.

    R_i: [3, 3] body-to-world rotation; v_i, p_i: [3] world velocity (m/s) and position (m);
    g_world: [3] gravity vector (m/s^2). Returns (R_j, v_j, p_j).
    """
    checks.check_rotation("R_i", R_i)
    for name, x in (("v_i", v_i), ("p_i", p_i), ("g_world", g_world)):
        checks.check_shape(name, x, (3,))
    dt = pre.dt
    R_j = R_i @ pre.dR
    v_j = v_i + g_world * dt + R_i @ pre.dv
    p_j = p_i + v_i * dt + 0.5 * g_world * dt * dt + R_i @ pre.dp
    return R_j, v_j, p_j


def relative_pose(pre: Preintegrated, v_body: Array, g_body: Array, T_cam_to_imu: Array) -> Array:
    """Relative camera motion T_AB predicted by the IMU (A = frame at t_i, B = frame at t_j).

    Args:
      pre: preintegration over [t_A, t_B].
      v_body: [3] IMU velocity at t_A expressed in the IMU frame at t_A (m/s); from a world
        velocity v_W: ``R_world_imu_A.T @ v_W``.
      g_body: [3] gravity at t_A in the IMU frame at t_A (m/s^2): ``R_world_imu_A.T @ g_W``.
        Only the body-frame velocity and gravity direction are needed, never the global yaw.
      T_cam_to_imu: [4, 4] camera-to-IMU extrinsic, X_imu = R X_cam + t (EuRoC's cam0 T_BS,
        the inverse of Kalibr's T_cam_imu).

    Returns:
      T_AB: [4, 4] mapping points of camera A into camera B (X_B = R X_A + t).
    """
    checks.check_shape("v_body", v_body, (3,))
    checks.check_shape("g_body", g_body, (3,))
    checks.check_pose("T_cam_to_imu", T_cam_to_imu)
    v_body, g_body = jnp.asarray(v_body), jnp.asarray(g_body)
    dt = pre.dt
    # IMU at t_B expressed in the IMU frame at t_A: X_imuA = dR X_imuB + t
    t_AB_imu = v_body * dt + 0.5 * g_body * dt * dt + pre.dp
    imuB_to_imuA = se3(pre.dR, t_AB_imu)
    T_c2i = jnp.asarray(T_cam_to_imu, pre.dR.dtype)
    camB_to_camA = se3_inverse(T_c2i) @ imuB_to_imuA @ T_c2i
    return se3_inverse(camB_to_camA)


def relative_pose_covariance(pre: Preintegrated, cov: Array, v_body: Array, g_body: Array,
                             T_cam_to_imu: Array, velocity_cov: Array | None = None) -> Array:
    """Covariance [6, 6] of the camera motion :func:`relative_pose` predicts, for the prior.

    Carries the preintegration error (``cov`` [9, 9] of :func:`preintegrate_with_covariance`:
    dR Exp(dphi), dv + ddv, dp + ddp) and, optionally, the error of the velocity the
    increment starts from (``velocity_cov`` [3, 3], (m/s)^2 in the IMU frame at t_A) through
    the pose, to first order (one ``jax.jacfwd``). The result is in the convention of
    :mod:`jaxglue.uncertainty` and of ``prior_from_depth(pose_cov=...)``: T_AB's error as
    (Exp(dtheta) R, t + dt), over (rotation vector rad, translation m). Bias errors are not
    included; add them to ``cov`` (rotation block: (bias std x dt)^2) if the biases are uncertain.

    Args: pre, v_body, g_body, T_cam_to_imu as in :func:`relative_pose`.
    """
    checks.check_shape("cov", cov, (9, 9))
    checks.check_finite("cov", cov)
    if velocity_cov is not None:
        checks.check_shape("velocity_cov", velocity_cov, (3, 3))
        checks.check_finite("velocity_cov", velocity_cov)
    dtype = pre.dR.dtype
    vcov = jnp.zeros((3, 3), dtype) if velocity_cov is None else jnp.asarray(velocity_cov, dtype)
    return _relative_pose_covariance(pre, jnp.asarray(cov, dtype), jnp.asarray(v_body, dtype),
                                     jnp.asarray(g_body, dtype), jnp.asarray(T_cam_to_imu, dtype), vcov)


@jax.jit
def _relative_pose_covariance(pre, cov, v_body, g_body, T_cam_to_imu, vcov):
    T0 = relative_pose(pre, v_body, g_body, T_cam_to_imu)

    def err(e):  # e = [dphi, ddv, ddp, dv_body] -> (dtheta, dt) of T_AB
        p = Preintegrated(pre.dR @ so3_exp(e[:3]), pre.dv + e[3:6], pre.dp + e[6:9], pre.dt)
        T = relative_pose(p, v_body + e[9:], g_body, T_cam_to_imu)
        return jnp.concatenate([so3_log(T[:3, :3] @ T0[:3, :3].T), T[:3, 3] - T0[:3, 3]])

    J = jax.jacfwd(err)(jnp.zeros(12, cov.dtype))
    C = jnp.zeros((12, 12), cov.dtype).at[:9, :9].set(cov).at[9:, 9:].set(vcov)
    out = J @ C @ J.T
    return 0.5 * (out + out.T)


def imu_window(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, t_start: float, t_end: float,
               size: int | None = None) -> ImuWindow:
    """Cut the IMU samples of one frame pair out of a sequence, with exact endpoints.

    Samples strictly inside (t_start, t_end) are kept, and samples at t_start and t_end are
    added by linear interpolation of the neighbouring measurements, so the integration runs
    over exactly [t_start, t_end]. The result is padded to `size` (default: the smallest of
    IMU_BUCKETS that fits) so that pairs share compiled code.

    Args:
      t: [M] sequence timestamps in seconds (float64, absolute times are fine here).
      gyro, accel: [M, 3].   t_start < t_end: the two frame times, inside [t[0], t[-1]].

    Raises:
      ValueError for mismatched shapes, NaN, non-increasing `t`, an empty or zero-length
      interval, an interval not covered by the IMU data, or a `size` that is too small.
    """
    t = np.asarray(t, np.float64)
    gyro, accel = np.asarray(gyro, np.float64), np.asarray(accel, np.float64)
    dims = checks.check_shape("t", t, ("M",))
    checks.check_shape("gyro", gyro, ("M", 3), dims)
    checks.check_shape("accel", accel, ("M", 3), dims)
    for name, v in (("t", t), ("gyro", gyro), ("accel", accel)):
        checks.check_finite(name, v)
    checks.check_increasing("t", t)
    if not np.isfinite(t_start) or not np.isfinite(t_end) or not t_end > t_start:
        raise ValueError(f"t_end: must be greater than t_start, got t_start={t_start!r}, "
                         f"t_end={t_end!r} (zero-length or reversed interval)")
    if dims["M"] < 2 or t_start < t[0] or t_end > t[-1]:
        raise ValueError(f"t_start, t_end: interval [{t_start!r}, {t_end!r}] is not covered by "
                         f"the IMU data [{t[0] if len(t) else None!r}, {t[-1] if len(t) else None!r}]")
    # interior samples closer than MIN_STEP to an endpoint would make a degenerate step
    inside = (t > t_start + MIN_STEP) & (t < t_end - MIN_STEP)
    ts = np.concatenate([[t_start], t[inside], [t_end]])
    g = np.stack([np.interp(ts, t, gyro[:, c]) for c in range(3)], -1)
    a = np.stack([np.interp(ts, t, accel[:, c]) for c in range(3)], -1)
    n = len(ts)
    if size is None:
        fitting = [b for b in IMU_BUCKETS if b >= n]
        size = fitting[0] if fitting else int(2 ** np.ceil(np.log2(n)))
    if size < n:
        raise ValueError(f"size: {size} is smaller than the {n} samples of the interval")
    pad = size - n
    mask = np.concatenate([np.ones(n, bool), np.zeros(pad, bool)])
    # padding repeats the last sample (its step length is zeroed by the mask anyway)
    ts_rel = np.concatenate([ts - t_start, np.full(pad, ts[-1] - t_start)])
    g = np.concatenate([g, np.repeat(g[-1:], pad, 0)])
    a = np.concatenate([a, np.repeat(a[-1:], pad, 0)])
    return ImuWindow(ts_rel, g, a, mask)
