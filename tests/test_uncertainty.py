"""Per-keypoint prior widths: the motion covariance propagated through the warp."""

from __future__ import annotations

import numpy as np
import pytest

import jaxglue
from jaxglue import prior as P
from jaxglue import uncertainty as U
from jaxglue.data.motion import PriorError, pose_with_error

K = np.array([[500.0, 0, 320], [0, 480.0, 240], [0, 0, 1]], np.float32)
SIZE = (480, 640)


def np_so3_exp(w):
    th = np.linalg.norm(w)
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + np.sin(th) / th * W + (1 - np.cos(th)) / th ** 2 * W @ W


def np_warp(uv, z, T, delta, inverse=False):
    """NumPy reference: pixel uv [2] with depth z through (exp(dtheta) R, t + dt) (or its inverse)."""
    T = np.asarray(T, np.float64)
    R = np_so3_exp(delta[:3]) @ T[:3, :3]
    t = T[:3, 3] + delta[3:]
    if inverse:
        R, t = R.T, -R.T @ t
    Kd = K.astype(np.float64)
    X = z * np.linalg.solve(Kd, [uv[0], uv[1], 1.0])
    Y = Kd @ (R @ X + t)
    return Y[:2] / Y[2]


def scene(rng, n=30):
    kpts = rng.uniform([20, 20], [620, 460], (n, 2)).astype(np.float32)
    z = rng.uniform(0.6, 4.0, n).astype(np.float32)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = np_so3_exp(np.array([0.04, -0.08, 0.03]))
    T[:3, 3] = [0.12, -0.04, 0.15]
    return kpts, z, T


# the inverse direction in the slow suite (~10 s)
@pytest.mark.parametrize("inverse", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_jacobians_match_numpy_central_differences(rng, x64, inverse):
    kpts, z, T = scene(rng, 12)
    kpts, z = kpts.astype(np.float64), z.astype(np.float64)
    J_pose, J_z = U.warp_jacobians(kpts, z, K.astype(np.float64),
                                   K.astype(np.float64), T.astype(np.float64), inverse)
    h = 1e-6
    for n in range(len(kpts)):
        for a in range(6):
            e = np.zeros(6)
            e[a] = h
            num = (np_warp(kpts[n], z[n], T, e, inverse) - np_warp(kpts[n], z[n], T, -e, inverse)) / (2 * h)
            np.testing.assert_allclose(np.asarray(J_pose)[n, :, a], num, rtol=1e-5, atol=1e-5)
        num_z = (np_warp(kpts[n], z[n] + h, T, np.zeros(6), inverse)
                 - np_warp(kpts[n], z[n] - h, T, np.zeros(6), inverse)) / (2 * h)
        np.testing.assert_allclose(np.asarray(J_z)[n], num_z, rtol=1e-5, atol=1e-5)


def test_analytic_rotation_and_translation_widths():
    """Identity motion, a keypoint at the principal point: a pan of std s moves it by f s, a
    roll not at all; a sideways translation of std s_t at depth z by f s_t / z."""
    kp = np.array([[320.0, 240.0]], np.float32)
    z = np.array([2.0], np.float32)
    s = np.radians(0.5)
    cov = np.asarray(U.predicted_covariance(kp, z, K, K, np.eye(4, dtype=np.float32),
                                            np.diag([s ** 2, s ** 2, s ** 2, 0, 0, 0]).astype(np.float32),
                                            depth_std_rel=0.0, keypoint_std_px=1e-3))[0]
    np.testing.assert_allclose(np.diag(cov), [(500 * s) ** 2, (480 * s) ** 2], rtol=1e-4)
    assert abs(cov[0, 1]) < 1e-6
    cov_t = np.asarray(U.predicted_covariance(kp, z, K, K, np.eye(4, dtype=np.float32),
                                              np.diag([0, 0, 0, 0.01 ** 2, 0, 0]).astype(np.float32),
                                              depth_std_rel=0.3, keypoint_std_px=1e-3))[0]
    # depth error moves a centred point of an identity motion nowhere
    np.testing.assert_allclose(cov_t, np.diag([(500 * 0.01 / 2.0) ** 2, 1e-6]), rtol=1e-4, atol=1e-7)


def test_covariance_agrees_with_monte_carlo(rng):
    kpts, z, T = scene(rng, 20)
    C = U.pose_covariance(0.4, 0.01).astype(np.float64)
    cov = np.asarray(U.predicted_covariance(kpts, z, K, K, T, C.astype(np.float32), depth_std_rel=0.0,
                                            keypoint_std_px=1e-4))
    L = np.linalg.cholesky(C)
    n = 4000
    deltas = (L @ rng.normal(size=(6, n))).T
    X = z[:, None] * np.linalg.solve(K.astype(np.float64), np.c_[kpts, np.ones(len(kpts))].T).T   # [N, 3]
    samples = np.empty((n, len(kpts), 2))
    for s, d in enumerate(deltas):                       # NumPy reference, one pose error at a time
        Y = (K @ ((np_so3_exp(d[:3]) @ T[:3, :3]) @ X.T + (T[:3, 3] + d[3:])[:, None])).T
        samples[s] = Y[:, :2] / Y[:, 2:]
    emp = np.einsum("sni,snj->nij", samples - samples.mean(0), samples - samples.mean(0)) / n
    # 4000 samples: ~2.2 % standard error on a variance; first-order propagation is exact to ~1e-3 here
    np.testing.assert_allclose(np.diagonal(emp, axis1=1, axis2=2), np.diagonal(cov, axis1=1, axis2=2), rtol=0.1)


def test_metric_is_scaled_inverse_covariance_and_identity_for_the_reference_width(rng):
    A = rng.normal(size=(10, 2, 2))
    cov = np.einsum("nij,nkj->nik", A, A) * 50 + np.eye(2) * 2
    M = np.asarray(U.covariance_metric(cov.astype(np.float32), SIZE), np.float64)
    S = cov / np.outer([640.0, 480.0], [640.0, 480.0])[None]
    np.testing.assert_allclose(np.einsum("nki,nkj->nij", M, M), U.METRIC_SCALE * np.linalg.inv(S), rtol=1e-4)
    ref = np.broadcast_to(np.diag([U.METRIC_SCALE * 640 ** 2, U.METRIC_SCALE * 480 ** 2]), (3, 2, 2))
    np.testing.assert_allclose(np.asarray(U.covariance_metric(ref.astype(np.float32), SIZE)),
                               np.broadcast_to(np.eye(2), (3, 2, 2)), atol=1e-5)


def test_prior_with_covariance_both_ways_and_mahalanobis_distances(rng):
    kA, zA, T = scene(rng, 25)
    kB, zB, _ = scene(rng, 18)
    C = U.pose_covariance(1.0, 0.02)
    point = P.prior_from_keypoint_depth(kA, zA, kB, zB, K, K, T, SIZE, SIZE)
    assert point.metric_AB is None and point.metric_BA is None
    pr = P.prior_from_keypoint_depth(kA, zA, kB, zB, K, K, T, SIZE, SIZE, pose_cov=C)
    assert pr.metric_AB.shape == (25, 2, 2) and pr.metric_BA.shape == (18, 2, 2)
    np.testing.assert_allclose(pr.pred_AB, point.pred_AB)        # the widths change nothing else
    cov_AB = np.asarray(U.predicted_covariance(kA, zA, K, K, T, C), np.float64)
    S = cov_AB / np.outer([640.0, 480.0], [640.0, 480.0])[None]
    d = (kB[None] - np.asarray(pr.pred_AB)[:, None]) / np.array([640.0, 480.0])   # [N_A, N_B, 2]
    ref = U.METRIC_SCALE * np.einsum("nmi,nij,nmj->nm", d, np.linalg.inv(S), d)
    np.testing.assert_allclose(np.asarray(pr.d2_AB), ref, rtol=2e-3, atol=1e-7)
    # a wider covariance gives smaller distances, everywhere
    wide = P.prior_from_keypoint_depth(kA, zA, kB, zB, K, K, T, SIZE, SIZE, pose_cov=C * 4)
    assert np.all(np.asarray(wide.d2_AB) <= np.asarray(pr.d2_AB) + 1e-9)
    # the depth-map builder agrees with the keypoint-depth one
    depth = np.full((480, 640), 2.0, np.float32)
    a = P.prior_from_depth(kA, kB, depth, depth, K, K, T, pose_cov=C, depth_mode="nearest")
    b = P.prior_from_keypoint_depth(kA, np.full(25, 2.0, np.float32), kB, np.full(18, 2.0, np.float32), K, K, T,
                                    SIZE, SIZE, pose_cov=C)
    np.testing.assert_allclose(a.metric_AB, b.metric_AB, rtol=1e-5)
    np.testing.assert_allclose(a.metric_BA, b.metric_BA, rtol=1e-5)


def test_covariance_prior_bad_input(rng):
    kA, zA, T = scene(rng, 5)
    args = (kA, zA, kA, zA, K, K, T, SIZE, SIZE)
    with pytest.raises(ValueError, match="pose_cov.*6, 6"):
        P.prior_from_keypoint_depth(*args, pose_cov=np.eye(3))
    with pytest.raises(ValueError, match="pose_cov.*NaN"):
        P.prior_from_keypoint_depth(*args, pose_cov=np.full((6, 6), np.nan))
    with pytest.raises(ValueError, match="pose_cov.*positive semi-definite"):
        P.prior_from_keypoint_depth(*args, pose_cov=-np.eye(6))
    with pytest.raises(ValueError, match="pose_cov.*symmetric"):
        P.prior_from_keypoint_depth(*args, pose_cov=np.eye(6) + np.triu(np.ones((6, 6)), 1))
    with pytest.raises(ValueError, match="keypoint_std_px"):
        P.prior_from_keypoint_depth(*args, pose_cov=np.eye(6) * 1e-4, keypoint_std_px=0.0)
    with pytest.raises(ValueError, match="depth_std_rel"):
        P.prior_from_keypoint_depth(*args, pose_cov=np.eye(6) * 1e-4, depth_std_rel=-1.0)
    with pytest.raises(ValueError, match="rot_std_deg"):
        U.pose_covariance(-1.0, 0.0)


def test_match_reads_the_reference_width_as_a_point_prior_and_batches_mixed_priors(rng):
    """A covariance whose every row is the reference width (METRIC_SCALE) is the same prior as
    a point prior, so the model gives the same matches; match_batch takes point, covariance and
    missing priors together."""
    params = jaxglue.load("pretrained")
    kA, zA, T = scene(rng, 40)
    kB = P.prior_from_keypoint_depth(kA, zA, kA, zA, K, K, T, SIZE, SIZE).pred_AB + rng.normal(0, 1, (40, 2))
    kB = np.clip(kB, 1, 630).astype(np.float32)
    dA = rng.normal(size=(40, 128)).astype(np.float32)
    dB = (dA + 0.3 * rng.normal(size=dA.shape)).astype(np.float32)
    point = P.prior_from_keypoint_depth(kA, zA, kB, zA, K, K, T, SIZE, SIZE)
    eye = np.broadcast_to(np.eye(2, dtype=np.float32), (40, 2, 2))
    same = point._replace(metric_AB=eye, metric_BA=eye)
    r0 = jaxglue.match(params, (kA, kB), (dA, dB), point, image_size=SIZE)
    r1 = jaxglue.match(params, (kA, kB), (dA, dB), same, image_size=SIZE)
    np.testing.assert_array_equal(r0.matches0, r1.matches0)
    np.testing.assert_allclose(r0.matching_scores0, r1.matching_scores0, atol=1e-5)
    cov = P.prior_from_keypoint_depth(kA, zA, kB, zA, K, K, T, SIZE, SIZE, pose_cov=U.pose_covariance(0.2, 0.005))
    rs = jaxglue.match_batch(params, [dict(kpts=(kA, kB), desc=(dA, dB), prior=p, image_size=SIZE)
                                      for p in (point, cov, None)])
    np.testing.assert_array_equal(rs[0].matches0, r0.matches0)
    np.testing.assert_array_equal(rs[1].matches0, jaxglue.match(params, (kA, kB), (dA, dB), cov,
                                                                image_size=SIZE).matches0)


def test_prior_error_draws():
    T = np.eye(4)
    uni = PriorError(2.0, 0.04)
    a, cov = uni.draw(T, np.random.default_rng([0, 1, 2]))
    assert cov is None
    # "uniform" is the error of the training recipe before this model (same stream, same pose)
    rng = np.random.default_rng([0, 1, 2])
    np.testing.assert_allclose(a, pose_with_error(T, rng.uniform(0, 2.0), rng.uniform(0, 0.04), rng))
    err = PriorError(4.0, 0.08, "loguniform", 0.05, covariance=True, misstated=0.0)
    rots, stated = [], []
    for k in range(400):
        Tn, c = err.draw(T, np.random.default_rng(k))
        rots.append(np.degrees(np.linalg.norm(np.asarray(jaxglue.geometry.so3_log(Tn[:3, :3].astype(np.float32))))))
        stated.append(np.degrees(np.sqrt(3 * c[0, 0])))          # the RMS the covariance states
        assert c.shape == (6, 6) and np.allclose(c, np.diag(np.diag(c)))
    stated = np.array(stated)
    assert 0.05 <= stated.min() and stated.max() <= 4.0
    # log-uniform: as many draws below 0.45 deg (the geometric middle) as above
    assert 0.4 < np.mean(stated < np.sqrt(0.05 * 4.0)) < 0.6
    # the error drawn is the size stated: |dtheta|^2 / RMS^2 averages 1
    assert 0.85 < np.mean((np.array(rots) / stated) ** 2) < 1.15
    mis = PriorError(4.0, 0.08, "loguniform", 0.05, covariance=True, misstated=1.0)
    plain = PriorError(4.0, 0.08, "loguniform", 0.05, covariance=True, misstated=0.0)
    ratios = [mis.draw(T, np.random.default_rng(k))[1][0, 0] / plain.draw(T, np.random.default_rng(k))[1][0, 0]
              for k in range(50)]
    assert min(ratios) >= 1 / 16 - 1e-6 and max(ratios) <= 4 + 1e-6 and np.std(np.log(ratios)) > 0.3
    with pytest.raises(ValueError, match="covariance"):
        PriorError(2.0, 0.04, covariance=True)


@pytest.mark.parametrize("inverse", [False, True])
def test_epipolar_band_width_agrees_with_a_numpy_monte_carlo(rng, inverse):
    """The band's std: the nominal foot point's signed distance to the epipolar lines of
    sampled motions (and of A's keypoint shaken by its localisation error), in NumPy."""
    kpts, _, T = scene(rng, 12)
    C = U.pose_covariance(0.3, 0.01).astype(np.float64)
    kp_std = 0.7
    std = np.asarray(U.epipolar_line_std(kpts, K, K, T, C.astype(np.float32), SIZE, kp_std, inverse=inverse))
    Kd, wh = K.astype(np.float64), np.array([SIZE[1], SIZE[0]], np.float64)

    def lines(uv, R, t):   # [N, 3] unit-normal lines in normalised coordinates
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(Kd).T @ tx @ R @ np.linalg.inv(Kd)
        ln = (np.c_[uv, np.ones(len(uv))] @ F.T) * np.r_[wh, 1.0]
        return ln / np.linalg.norm(ln[:, :2], axis=1, keepdims=True)

    def motion(d):
        R, t = np_so3_exp(d[:3]) @ T[:3, :3].astype(np.float64), T[:3, 3].astype(np.float64) + d[3:]
        return (R.T, -R.T @ t) if inverse else (R, t)

    ln0 = lines(kpts.astype(np.float64), *motion(np.zeros(6)))
    foot = 0.5 - (ln0[:, :2] @ [0.5, 0.5] + ln0[:, 2])[:, None] * ln0[:, :2]
    L = np.linalg.cholesky(C)
    n = 3000
    dist = np.empty((n, len(kpts)))
    for s in range(n):
        ln = lines(kpts + kp_std * rng.normal(size=kpts.shape), *motion(L @ rng.normal(size=6)))
        b = kp_std * rng.normal(size=kpts.shape) / wh                      # B's keypoint off the point
        dist[s] = np.sum(ln[:, :2] * (foot + b), 1) + ln[:, 2]
    np.testing.assert_allclose(dist.std(0), std, rtol=0.08)


def test_epipolar_prior_with_covariance_is_a_band_of_that_width(rng):
    kpts, _, T = scene(rng, 40)
    kB = rng.uniform([20, 20], [620, 460], (35, 2)).astype(np.float32)
    line = P.prior_from_epipolar(kpts, kB, K, K, T, SIZE, SIZE)
    narrow = P.prior_from_epipolar(kpts, kB, K, K, T, SIZE, SIZE, pose_cov=U.pose_covariance(0.05, 0.001))
    wide = P.prior_from_epipolar(kpts, kB, K, K, T, SIZE, SIZE, pose_cov=U.pose_covariance(1.0, 0.02))
    std = np.asarray(U.epipolar_line_std(kpts, K, K, T, U.pose_covariance(0.05, 0.001), SIZE, 1.0))
    ok = np.asarray(line.valid_A)
    d2_line, d2_narrow, d2_wide = (np.asarray(p.d2_AB)[ok] for p in (line, narrow, wide))
    # the same lines, each distance rescaled by c / std^2 of its band
    np.testing.assert_allclose(d2_narrow, d2_line * (U.METRIC_SCALE / std[ok] ** 2)[:, None],
                               rtol=2e-3, atol=1e-6)
    assert np.all(d2_wide <= d2_narrow * (1 + 1e-5) + 1e-9)
    np.testing.assert_array_equal(np.asarray(narrow.pred_AB), np.asarray(line.pred_AB))
    with pytest.raises(ValueError, match="pose_cov"):
        P.prior_from_epipolar(kpts, kB, K, K, T, SIZE, SIZE, pose_cov=np.eye(5))
    # a pure rotation keeps the point prediction and its identity metric
    T0 = T.copy()
    T0[:3, 3] = 0
    rot = P.prior_from_epipolar(kpts, kB, K, K, T0, SIZE, SIZE, pose_cov=U.pose_covariance(0.3, 0.01))
    np.testing.assert_allclose(np.asarray(rot.metric_AB), np.broadcast_to(np.eye(2), (40, 2, 2)))
