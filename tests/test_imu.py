"""IMU preintegration: analytic cases, convergence orders, covariance, real EuRoC data."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import random_rotation_vectors
from jaxglue import geometry as g
from jaxglue import imu

G_W = np.array([0.0, 0.0, -9.81])
SECOND_ORDER = ("midpoint", "sls", "sls_foh")
FIRST_ORDER = ("euler", "sls_left")


def const_samples(w, a, T, n):
    t = np.linspace(0.0, T, n)
    return t, np.tile(w, (n, 1)), np.tile(a, (n, 1))


# ----------------------------------------------------------------------------- analytic trajectory

def traj_p(t):
    return jnp.array([1.2 * jnp.sin(1.7 * t), 0.8 * jnp.cos(2.3 * t), 0.5 * jnp.sin(3.1 * t)])


def traj_phi(t):
    return jnp.array([0.6 * jnp.sin(2.1 * t), 0.4 * jnp.sin(3.3 * t + 0.5), 1.5 * t])


def traj_state(t):
    """R_WB, v_W, p_W of the analytic body trajectory at times t [n] (float64)."""
    t = jnp.asarray(t, jnp.float64)
    R = jax.vmap(lambda s: g.so3_exp(traj_phi(s)))(t)
    v = jax.vmap(jax.jacfwd(traj_p))(t)
    return R, v, jax.vmap(traj_p)(t)


def traj_imu(t):
    """Exact gyro (J_r(phi) phi') and specific force (R^T (p'' - g)) at times t."""
    t = jnp.asarray(t, jnp.float64)

    def one(s):
        phi = traj_phi(s)
        w = g.so3_right_jacobian(phi) @ jax.jacfwd(traj_phi)(s)
        acc = jax.jacfwd(jax.jacfwd(traj_p))(s)
        return w, g.so3_exp(phi).T @ (acc - G_W)

    return jax.vmap(one)(t)


def true_deltas(t0, t1):
    (R, v, p) = traj_state(np.array([t0, t1]))
    dt = t1 - t0
    Ri = np.asarray(R[0])
    return (Ri.T @ np.asarray(R[1]), Ri.T @ np.asarray(v[1] - v[0] - G_W * dt),
            Ri.T @ np.asarray(p[1] - p[0] - v[0] * dt - 0.5 * G_W * dt * dt))


def delta_errors(pre, truth):
    dR, dv, dp = truth
    e_rot = np.rad2deg(float(g.rotation_angle(np.asarray(pre.dR).T @ dR)))
    return e_rot, float(np.linalg.norm(pre.dv - dv)), float(np.linalg.norm(pre.dp - dp))


# ----------------------------------------------------------------------------- kernels

def test_kernels_match_quadrature(rng, x64):
    d = 0.7
    s = np.linspace(0, d, 20001)
    for w in random_rotation_vectors(rng, 4, 3.0):
        E = np.asarray(g.so3_exp(s[:, None] * w))  # [S, 3, 3]
        G2 = np.trapezoid((d - s)[:, None, None] * E, s, axis=0) * 2 / d**2
        # triple integral: int_0^d (d - r)^2 / 2 Exp(r w) dr, normalised by 6 / d^3
        G3 = np.trapezoid(((d - s) ** 2 / 2)[:, None, None] * E, s, axis=0) * 6 / d**3
        np.testing.assert_allclose(imu.gamma2(w * d), G2, atol=1e-8)
        np.testing.assert_allclose(imu.gamma3(w * d), G3, atol=1e-8)


def test_kernels_series_branch_continuous(x64):
    for dtype, tol in ((np.float64, 1e-13), (np.float32, 3e-7)):
        thr = g.small_angle_threshold(dtype)
        axis = np.array([0.6, -0.48, 0.64])
        lo, hi = (thr * (1 - 1e-4) * axis).astype(dtype), (thr * (1 + 1e-4) * axis).astype(dtype)
        for f in (imu.gamma2, imu.gamma3):
            jump = np.abs(np.asarray(f(hi), np.float64) - np.asarray(f(lo), np.float64)).max()
            assert jump < 2e-4 * thr + tol, (f.__name__, dtype, jump)


# ----------------------------------------------------------------------------- exact cases

@pytest.mark.parametrize("method", imu.METHODS)
def test_constant_rotation_rate_is_exact(method, x64):
    w = np.array([0.3, -1.2, 2.0])
    t, G, A = const_samples(w, np.zeros(3), 0.5, 101)
    pre = imu.preintegrate(t, G, A, method=method)
    np.testing.assert_allclose(pre.dR, g.so3_exp(w * 0.5), atol=1e-10)
    assert np.isclose(pre.dt, 0.5)


@pytest.mark.parametrize("method", imu.METHODS)
def test_constant_acceleration_is_exact(method, x64):
    a = np.array([0.5, -0.2, 9.0])
    t, G, A = const_samples(np.zeros(3), a, 0.5, 101)
    pre = imu.preintegrate(t, G, A, method=method)
    np.testing.assert_allclose(pre.dv, a * 0.5, atol=1e-12)
    np.testing.assert_allclose(pre.dp, 0.5 * a * 0.25, atol=1e-12)


def test_helix_sls_exact_euler_not(x64):
    """Constant body-frame omega and a: the SLS closed form is exact, Euler is not."""
    w, a, T = np.array([0.3, -1.2, 2.0]), np.array([0.5, -0.2, 9.0]), 0.5
    t, G, A = const_samples(w, a, T, 101)
    dv_true = T * np.asarray(g.so3_left_jacobian(w * T)) @ a
    dp_true = 0.5 * T * T * np.asarray(imu.gamma2(w * T)) @ a
    err = {}
    for m in imu.METHODS:
        pre = imu.preintegrate(t, G, A, method=m)
        err[m] = (np.linalg.norm(pre.dv - dv_true), np.linalg.norm(pre.dp - dp_true))
    for m in ("sls", "sls_left", "sls_foh"):
        assert max(err[m]) < 1e-12, (m, err[m])
    # reference values (float64 NumPy): Euler |dv| 1.2e-2, |dp| 3.2e-3; midpoint 2.4e-5, 1.3e-5
    assert 0.8e-2 < err["euler"][0] < 1.6e-2 and 2.2e-3 < err["euler"][1] < 4.2e-3
    assert 1.5e-5 < err["midpoint"][0] < 3.5e-5 and 0.8e-5 < err["midpoint"][1] < 2e-5


def test_sls_left_equals_matrix_exponential(rng, x64):
    """sls_left: X_{k+1} = X_k expm(Xi_k dt) on the 5x5 state, for any inputs."""
    n = 41
    t = np.cumsum(np.r_[0.0, rng.uniform(0.002, 0.01, n - 1)])
    G, A = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 3
    X = np.eye(5)
    for k in range(n - 1):
        Xi = np.zeros((5, 5))
        Xi[:3, :3], Xi[:3, 3], Xi[3, 4] = np.asarray(g.hat(G[k])), A[k], 1.0
        X = X @ np.asarray(jax.scipy.linalg.expm(Xi * (t[k + 1] - t[k])))
    pre = imu.preintegrate(t, G, A, method="sls_left")
    np.testing.assert_allclose(pre.dR, X[:3, :3], atol=1e-10)
    np.testing.assert_allclose(pre.dv, X[:3, 3], atol=1e-10)
    np.testing.assert_allclose(pre.dp, X[:3, 4], atol=1e-10)


# ----------------------------------------------------------------------------- convergence

# float64 NumPy reference errors at 100 Hz (rot deg, |dv| m/s, |dp| m), window [0.3, 0.4] s
REF_100HZ = {"euler": (1.3e-1, 5.9e-3, 2.9e-4), "midpoint": (7.2e-4, 3.9e-5, 8.6e-6),
             "sls_left": (1.3e-1, 9.7e-3, 4.7e-4), "sls": (7.2e-4, 5.2e-5, 1.6e-5),
             "sls_foh": (3.6e-4, 3.6e-5, 1.7e-6)}


@pytest.mark.slow  # ~22 s (a compile per rate and method); the constant-rate analytic tests stay in the default suite
def test_sinusoidal_trajectory_convergence_orders(x64):
    t0, t1 = 0.3, 0.4
    truth = true_deltas(t0, t1)
    errors = {m: [] for m in imu.METHODS}
    for rate in (100, 200, 400, 800):
        t = np.linspace(t0, t1, int(round((t1 - t0) * rate)) + 1)
        w, f = traj_imu(t)
        for m in imu.METHODS:
            errors[m].append(delta_errors(imu.preintegrate(t - t0, w, f, method=m), truth))
    for m, errs in errors.items():
        e = np.array(errs)  # [rates, 3]
        np.testing.assert_allclose(e[0], REF_100HZ[m], rtol=0.15)
        ratios = e[:-1] / e[1:]  # per doubling of the rate
        want = 4.0 if m in SECOND_ORDER else 2.0
        assert np.all((ratios > 0.85 * want) & (ratios < 1.15 * want)), (m, ratios)
    # the first-order hold has the smallest position error of all
    assert errors["sls_foh"][1][2] < 0.5 * min(errors[m][1][2] for m in ("midpoint", "sls"))


# ----------------------------------------------------------------------------- world frame

def test_static_tilted_imu_integrates_to_rest(x64):
    R_WB = np.asarray(g.so3_exp(np.array([0.4, -0.3, 1.0])))
    f = R_WB.T @ (-G_W)
    t, G, A = const_samples(np.zeros(3), f, 1.0, 201)
    for m in imu.METHODS:
        pre = imu.preintegrate(t, G, A, method=m)
        R, v, p = imu.propagate(R_WB, np.zeros(3), np.zeros(3), pre, G_W)
        np.testing.assert_allclose(v, 0, atol=1e-10)
        np.testing.assert_allclose(p, 0, atol=1e-10)
        np.testing.assert_allclose(R, R_WB, atol=1e-12)


def test_relative_camera_pose_matches_ground_truth(rng, x64):
    t0, t1 = 0.3, 0.4
    t = np.linspace(t0, t1, 2001)
    w, f = traj_imu(t)
    pre = imu.preintegrate(t - t0, w, f, method="sls")
    R, v, p = traj_state(np.array([t0, t1]))
    T_c2i = np.asarray(g.se3(g.so3_exp(random_rotation_vectors(rng, 1)[0]), rng.normal(size=3) * 0.1))
    R0 = np.asarray(R[0])
    T_AB = imu.relative_pose(pre, R0.T @ np.asarray(v[0]), R0.T @ G_W, T_c2i)
    pose_imu = np.asarray(g.se3(R, p))                 # IMU-to-world at t0, t1
    pose_cam = pose_imu @ T_c2i                        # camera-to-world
    T_gt = np.asarray(g.relative_pose_from_world(pose_cam[0], pose_cam[1]))
    e_R, e_t = g.pose_error(T_AB, T_gt)
    assert e_R < 1e-6 and e_t < 1e-8, (e_R, e_t)  # reference: 1.8e-8 deg, 4e-10 m at 20 kHz


# ----------------------------------------------------------------------------- padding / compose

@pytest.mark.parametrize("method", imu.METHODS)
def test_split_and_compose_equals_one_pass(method, x64):
    t0, t1 = 0.3, 0.5
    t = np.linspace(t0, t1, 81)
    w, f = traj_imu(t)
    w, f = np.asarray(w), np.asarray(f)
    full = imu.preintegrate(t - t0, w, f, method=method)
    k = 37
    first = imu.preintegrate(t[: k + 1] - t0, w[: k + 1], f[: k + 1], method=method)
    second = imu.preintegrate(t[k:] - t[k], w[k:], f[k:], method=method)
    both = imu.compose(first, second)
    for a, b in zip(full, both):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_padding_changes_nothing_and_compiles_once(rng):
    n, size = 23, 32
    t = np.linspace(0, 0.1, n).astype(np.float32)
    w, f = rng.normal(size=(n, 3)).astype(np.float32), rng.normal(size=(n, 3)).astype(np.float32)
    ref = imu.preintegrate(t, w, f, method="sls")

    def padded(m):
        tp = np.concatenate([t[:m], np.full(size - m, 99.0, np.float32)])  # junk in the padding
        wp = np.concatenate([w[:m], rng.normal(size=(size - m, 3)).astype(np.float32)])
        fp = np.concatenate([f[:m], rng.normal(size=(size - m, 3)).astype(np.float32)])
        return tp, wp, fp, np.arange(size) < m

    out = imu.preintegrate(*padded(n), method="sls")
    for a, b in zip(ref, out):
        np.testing.assert_allclose(a, b, atol=1e-6)
    before = imu._preintegrate._cache_size()
    for m in (5, 12, 20):
        imu.preintegrate(*padded(m), method="sls")
    assert imu._preintegrate._cache_size() == before  # one compiled function for the bucket


def test_float32_close_to_float64(x64):
    t0, t1 = 0.3, 0.4
    t = np.linspace(t0, t1, 21)
    w, f = traj_imu(t)
    for m in imu.METHODS:
        p64 = imu.preintegrate(t - t0, w, f, method=m)
        p32 = imu.preintegrate((t - t0).astype(np.float32), np.asarray(w, np.float32),
                               np.asarray(f, np.float32), method=m)
        assert p32.dR.dtype == np.float32
        for a, b in zip(p64, p32):
            np.testing.assert_allclose(a, b, atol=2e-6)


# ----------------------------------------------------------------------------- covariance

def forster_covariance(t, w, a, sg, sa):
    """Forster et al.'s analytic A, B recursion (Euler), in NumPy: the oracle."""
    cov, dR = np.zeros((9, 9)), np.eye(3)
    for k in range(len(t) - 1):
        d = t[k + 1] - t[k]
        E = np.asarray(g.so3_exp(w[k] * d))
        Jr = np.asarray(g.so3_right_jacobian(w[k] * d))
        ah = np.asarray(g.hat(a[k]))
        A = np.eye(9)
        A[:3, :3] = E.T
        A[3:6, :3] = -dR @ ah * d
        A[6:9, :3] = -0.5 * dR @ ah * d * d
        A[6:9, 3:6] = np.eye(3) * d
        B = np.zeros((9, 6))
        B[:3, :3], B[3:6, 3:], B[6:9, 3:] = Jr * d, dR * d, 0.5 * dR * d * d
        Q = np.diag([sg**2 / d] * 3 + [sa**2 / d] * 3)
        cov = A @ cov @ A.T + B @ Q @ B.T
        dR = dR @ E
    return cov


def test_covariance_euler_equals_forster(rng, x64):
    t = np.cumsum(np.r_[0.0, rng.uniform(0.004, 0.006, 30)])
    w, a = rng.normal(size=(31, 3)), rng.normal(size=(31, 3)) + [0, 0, 9.81]
    noise = imu.EUROC_NOISE
    _, cov = imu.preintegrate_with_covariance(t, w, a, noise, method="euler")
    ref = forster_covariance(t, w, a, noise.gyroscope_noise_density, noise.accelerometer_noise_density)
    np.testing.assert_allclose(cov, ref, rtol=1e-9, atol=1e-20)


@pytest.mark.parametrize("method", ["euler", "sls"])
def test_covariance_matches_monte_carlo(method, x64):
    t0, t1 = 0.3, 0.4
    t = np.linspace(t0, t1, 21)
    w, f = (np.asarray(x) for x in traj_imu(t))
    noise = imu.ImuNoise(gyroscope_noise_density=2e-3, accelerometer_noise_density=2e-2)
    nom, cov = imu.preintegrate_with_covariance(t - t0, w, f, noise, method=method)
    d = np.diff(t)
    n_mc = 10000
    key_g, key_a = jax.random.split(jax.random.PRNGKey(0))
    # per-interval white noise of variance sigma^2 / dt, the same on both samples of a step
    eg = jax.random.normal(key_g, (n_mc, 20, 3), jnp.float64) * (noise.gyroscope_noise_density / np.sqrt(d))[:, None]
    ea = jax.random.normal(key_a, (n_mc, 20, 3), jnp.float64) * (noise.accelerometer_noise_density / np.sqrt(d))[:, None]

    def run(eg1, ea1):
        xs = imu._StepInput(jnp.asarray(d), w[:-1] + eg1, f[:-1] + ea1, w[1:] + eg1, f[1:] + ea1)
        out, _ = jax.lax.scan(lambda s, x: (imu._step(s, x, method), None), imu.identity(jnp.float64), xs)
        return jnp.concatenate([g.so3_log(nom.dR.T @ out.dR), out.dv - nom.dv, out.dp - nom.dp])

    err = np.asarray(jax.jit(jax.vmap(run))(eg, ea))
    cov_mc = np.cov(err.T)
    np.testing.assert_allclose(np.diag(cov_mc), np.diag(cov), rtol=0.06)
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(cov_mc / np.outer(sd, sd), cov / np.outer(sd, sd), atol=0.05)


def test_relative_pose_covariance_matches_monte_carlo(rng, x64):
    """The camera-motion covariance for the prior: preintegration and start-velocity errors
    sampled, pushed through relative_pose exactly, against the first-order propagation."""
    t0, t1 = 0.3, 0.5
    t = np.linspace(t0, t1, 41)
    w, f = (np.asarray(x) for x in traj_imu(t))
    noise = imu.ImuNoise(gyroscope_noise_density=2e-3, accelerometer_noise_density=2e-2)
    pre, cov = imu.preintegrate_with_covariance(t - t0, w, f, noise)
    R, v, _ = traj_state(np.array([t0, t1]))
    R0 = np.asarray(R[0])
    v_b, g_b = R0.T @ np.asarray(v[0]), R0.T @ G_W
    T_c2i = np.asarray(g.se3(g.so3_exp(random_rotation_vectors(rng, 1)[0]), rng.normal(size=3) * 0.1))
    vcov = np.diag([0.02, 0.01, 0.03]) ** 2
    C = np.asarray(imu.relative_pose_covariance(pre, cov, v_b, g_b, T_c2i, velocity_cov=vcov))
    T0 = np.asarray(imu.relative_pose(pre, v_b, g_b, T_c2i))
    full = np.zeros((12, 12))
    full[:9, :9], full[9:, 9:] = np.asarray(cov), vcov
    e = jnp.asarray(rng.multivariate_normal(np.zeros(12), full, size=8000))

    def sample(ei):
        p = imu.Preintegrated(pre.dR @ g.so3_exp(ei[:3]), pre.dv + ei[3:6], pre.dp + ei[6:9], pre.dt)
        T = imu.relative_pose(p, v_b + ei[9:], g_b, T_c2i)
        return jnp.concatenate([g.so3_log(T[:3, :3] @ T0[:3, :3].T), T[:3, 3] - T0[:3, 3]])

    d = np.asarray(jax.jit(jax.vmap(sample))(e))
    cov_mc = np.cov(d.T)
    sd = np.sqrt(np.diag(C))
    np.testing.assert_allclose(np.diag(cov_mc), np.diag(C), rtol=0.08)   # 8000 samples: ~1.6 % std
    np.testing.assert_allclose(cov_mc / np.outer(sd, sd), C / np.outer(sd, sd), atol=0.05)
    # the start velocity's error enters the translation as dt^2 x its variance, the rotation not at all
    C0 = np.asarray(imu.relative_pose_covariance(pre, cov, v_b, g_b, T_c2i))
    np.testing.assert_allclose(np.trace(C - C0), float(pre.dt) ** 2 * np.trace(vcov), rtol=1e-6)
    np.testing.assert_allclose(C[:3, :3], C0[:3, :3], atol=1e-15)
    with pytest.raises(ValueError, match="cov"):
        imu.relative_pose_covariance(pre, np.full((9, 9), np.nan), v_b, g_b, T_c2i)
    with pytest.raises(ValueError, match="velocity_cov"):
        imu.relative_pose_covariance(pre, cov, v_b, g_b, T_c2i, velocity_cov=np.eye(2))


def test_gradients_and_bias_jacobians_finite(x64):
    t = np.linspace(0, 0.1, 21)
    w, f = (np.asarray(x) for x in traj_imu(t + 0.3))

    def dp_of_bias(bg, ba):
        return imu.preintegrate(t, w, f, gyro_bias=bg, accel_bias=ba, method="sls").dp

    Jg, Ja = jax.jacfwd(dp_of_bias, argnums=(0, 1))(jnp.zeros(3), jnp.zeros(3))
    # d dp / d b_a = -int int dR: close to -dt^2/2 I for a short window
    np.testing.assert_allclose(Ja, -0.5 * 0.1**2 * np.eye(3), atol=2e-3)
    eps = 1e-6
    fd = (dp_of_bias(jnp.array([eps, 0, 0]), jnp.zeros(3)) - dp_of_bias(jnp.array([-eps, 0, 0]), jnp.zeros(3))) / (2 * eps)
    np.testing.assert_allclose(Jg[:, 0], fd, atol=1e-8)
    # zero rotation rate exactly: gradients stay finite
    gr = jax.grad(lambda w_: imu.preintegrate(t, w_, f).dp.sum())(jnp.zeros((21, 3)))
    assert np.all(np.isfinite(gr))


# ----------------------------------------------------------------------------- windows, bad input

def test_imu_window_exact_endpoints_and_interpolation():
    t = 1.3e9 + np.arange(0, 1.0, 0.005)  # absolute Unix times are fine on the host side
    gyro = np.stack([t - t[0], 2 * (t - t[0]), np.ones_like(t)], 1)
    accel = np.ones((len(t), 3))
    win = imu.imu_window(t, gyro, accel, t[10] + 0.0012, t[30] + 0.003)
    n = int(win.mask.sum())
    assert n == 22 and len(win.t) == 32 and not win.mask[n:].any()  # 19 inside + 2 endpoints
    assert win.t[0] == 0.0 and np.isclose(win.t[n - 1], (t[30] + 0.003) - (t[10] + 0.0012))
    np.testing.assert_allclose(win.gyro[0, 0], t[10] + 0.0012 - t[0], atol=1e-6)
    # no sample strictly inside: a single interpolated step
    one = imu.imu_window(t, gyro, accel, t[3] + 0.001, t[3] + 0.002)
    assert one.mask.sum() == 2
    pre = imu.preintegrate(win.t.astype(np.float32), win.gyro.astype(np.float32),
                           win.accel.astype(np.float32), win.mask)
    assert np.isclose(float(pre.dt), win.t[n - 1], atol=1e-6)


def test_imu_window_bad_input():
    t = np.arange(0, 1.0, 0.005)
    G = np.zeros((len(t), 3))
    with pytest.raises(ValueError, match="t_end: must be greater"):
        imu.imu_window(t, G, G, 0.5, 0.5)
    with pytest.raises(ValueError, match="not covered"):
        imu.imu_window(t, G, G, 0.5, 1.5)
    t_bad = t.copy()
    t_bad[7] = t_bad[6]
    with pytest.raises(ValueError, match=r"t: timestamps must be strictly increasing; t\[7\]"):
        imu.imu_window(t_bad, G, G, 0.1, 0.2)
    with pytest.raises(ValueError, match="size: 8 is smaller"):
        imu.imu_window(t, G, G, 0.1, 0.2, size=8)
    with pytest.raises(ValueError, match="gyro: expected shape"):
        imu.imu_window(t, G[:-1], G, 0.1, 0.2)


def test_preintegrate_bad_input():
    t = np.linspace(0, 0.1, 11, dtype=np.float32)
    G = np.zeros((11, 3), np.float32)
    with pytest.raises(ValueError, match="method"):
        imu.preintegrate(t, G, G, method="rk4")
    with pytest.raises(ValueError, match="accel: expected shape"):
        imu.preintegrate(t, G, G[:, :2])
    with pytest.raises(ValueError, match="t: expected shape"):
        imu.preintegrate(t[:-1], G, G)
    G_nan = G.copy()
    G_nan[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"gyro: contains 1 non-finite value\(s\) \(NaN/inf\), first at index \(3, 1\)"):
        imu.preintegrate(t, G_nan, G)
    with pytest.raises(ValueError, match="strictly increasing"):
        imu.preintegrate(t[::-1].copy(), G, G)
    with pytest.raises(ValueError, match="prefix"):
        imu.preintegrate(t, G, G, mask=np.arange(11) % 2 == 0)
    with pytest.raises(ValueError, match="zero length"):
        imu.preintegrate(t, G, G, mask=np.arange(11) < 1)
    with pytest.raises(ValueError, match="at least 2 IMU samples"):
        imu.preintegrate(t[:1], G[:1], G[:1])
    with pytest.raises(ValueError, match="absolute timestamps"):
        imu.preintegrate(t + 1.3e9, G, G)
    with pytest.raises(ValueError, match="T_cam_to_imu"):
        imu.relative_pose(imu.identity(), np.zeros(3), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="R_i: not a proper rotation"):
        imu.propagate(2 * np.eye(3), np.zeros(3), np.zeros(3), imu.identity(), G_W)


# ----------------------------------------------------------------------------- real data

def test_euroc_real_imu_reproduces_ground_truth(shared_data, x64):
    """EuRoC V1_01 segment: IMU with GT biases and velocity reproduces the GT motion.

    Measured over 42 windows each (median / max): 0.1 s: 0.02 / 0.05 deg, 0.4 / 1.1 mm;
    0.5 s: 0.05 / 0.14 deg, 7.5 / 22 mm (sls). GT is 40 Hz Vicon-based, IMU 200 Hz.
    """
    d = shared_data / "euroc_v101_micro" / "extra_v101_segment_gt_imu_no_images"
    cam_yaml = shared_data / "euroc_v101_micro" / "mav0" / "cam0" / "sensor.yaml"
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    gt = np.loadtxt(d / "gt0_data.csv", delimiter=",", comments="#")
    im = np.loadtxt(d / "imu0_data.csv", delimiter=",", comments="#")
    tg, ti = gt[:, 0] * 1e-9, im[:, 0] * 1e-9
    T_c2i = parse_euroc_T_BS(cam_yaml)
    limits = {4: (0.06, 1.5e-3, 0.1, 2.5e-3), 20: (0.15, 12e-3, 0.3, 30e-3)}  # med/max deg, m
    for gap, (med_R, med_p, max_R, max_p) in limits.items():
        e_R, e_p, e_cR, e_ct = [], [], [], []
        for i in range(10, len(gt) - gap, 37):
            j = i + gap
            if tg[i] < ti[0] or tg[j] > ti[-1]:
                continue
            win = imu.imu_window(ti - ti[0], im[:, 1:4], im[:, 4:7], tg[i] - ti[0], tg[j] - ti[0])
            pre = imu.preintegrate(win.t, win.gyro, win.accel, win.mask,
                                   gyro_bias=gt[i, 11:14], accel_bias=gt[i, 14:17])
            Ri, Rj = (np.asarray(g.quat_to_rotmat(gt[k, 4:8], "wxyz")) for k in (i, j))
            R, v, p = imu.propagate(Ri, gt[i, 8:11], gt[i, 1:4], pre, G_W)
            e_R.append(np.rad2deg(float(g.rotation_angle(np.asarray(R).T @ Rj))))
            e_p.append(float(np.linalg.norm(np.asarray(p) - gt[j, 1:4])))
            # the same through the camera: T_AB of cam0 vs GT
            T_AB = imu.relative_pose(pre, Ri.T @ gt[i, 8:11], Ri.T @ G_W, T_c2i)
            pose_i = np.asarray(g.se3(Ri, gt[i, 1:4])) @ T_c2i
            pose_j = np.asarray(g.se3(Rj, gt[j, 1:4])) @ T_c2i
            cR, ct = g.pose_error(T_AB, g.relative_pose_from_world(pose_i, pose_j))
            e_cR.append(float(cR))
            e_ct.append(float(ct))
        assert len(e_R) >= 30
        assert np.median(e_R) < med_R and np.max(e_R) < max_R, (gap, np.median(e_R), np.max(e_R))
        assert np.median(e_p) < med_p and np.max(e_p) < max_p, (gap, np.median(e_p), np.max(e_p))
        np.testing.assert_allclose(e_cR, e_R, atol=1e-6)  # a rigid extrinsic keeps the angle
        assert np.median(e_ct) < med_p and np.max(e_ct) < max_p


def parse_euroc_T_BS(path) -> np.ndarray:
    """T_BS (sensor-to-body, row-major 4x4) from an EuRoC sensor.yaml."""
    text = path.read_text()
    data = text[text.index("T_BS"):]
    data = data[data.index("data:") + 5:]
    vals = [float(v) for v in data[data.index("[") + 1:data.index("]")].replace("\n", " ").split(",")]
    return np.array(vals).reshape(4, 4)
