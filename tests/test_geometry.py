"""SO(3), SE(3) and pinhole-camera functions against independent references (OpenCV, NumPy)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import random_rotation_vectors
from jaxglue import geometry as g


def np_rodrigues(phi: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(phi, np.float64).reshape(3, 1))
    return R


# ----------------------------------------------------------------------------- SO(3)

def test_hat_vee(rng, x64):
    w, v = rng.normal(size=3), rng.normal(size=3)
    W = np.asarray(g.hat(w))
    np.testing.assert_allclose(W @ v, np.cross(w, v), atol=1e-15)
    np.testing.assert_allclose(W, -W.T)
    np.testing.assert_allclose(g.vee(W), w, atol=1e-15)


def test_exp_matches_opencv_rodrigues(rng, x64):
    phis = random_rotation_vectors(rng, 50)
    R = np.asarray(g.so3_exp(phis))
    for p, r in zip(phis, R):
        np.testing.assert_allclose(r, np_rodrigues(p), atol=1e-12)


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-12), (np.float32, 2e-6)])
def test_log_inverts_exp_everywhere(rng, x64, dtype, tol):
    # generic angles plus the hard cases: tiny angles, the series threshold, and near/at pi
    axis = rng.normal(size=(8, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    thr = g.small_angle_threshold(dtype)
    angles = [0.0, 1e-9, 1e-6, 1e-3, thr * 0.999, thr * 1.001, 1.0, 2.5, np.pi - 1e-4, np.pi - 1e-6]
    phis = np.concatenate([a * axis for a in angles] + [random_rotation_vectors(rng, 30, 3.0)])
    R = g.so3_exp(phis.astype(dtype))
    assert R.dtype == dtype
    back = np.asarray(g.so3_log(R), np.float64)
    # compare rotations (near pi, phi and -phi are the same rotation)
    R2 = np.stack([np_rodrigues(p) for p in back])
    R1 = np.stack([np_rodrigues(p) for p in phis])
    assert np.abs(R2 - R1).max() < 10 * tol
    small = np.linalg.norm(phis, axis=1) < 3.0
    np.testing.assert_allclose(back[small], phis[small], atol=10 * tol)


def test_log_at_exactly_pi(x64):
    for axis in np.eye(3):
        R = np_rodrigues(np.pi * axis)
        phi = np.asarray(g.so3_log(R))
        assert np.isclose(np.linalg.norm(phi), np.pi, atol=1e-9)
        np.testing.assert_allclose(np.abs(phi), np.pi * axis, atol=1e-9)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_gradients_finite_at_zero(x64, dtype):
    z = jnp.zeros(3, dtype)
    for f in (lambda p: g.so3_exp(p).sum(), lambda p: g.so3_log(g.so3_exp(p)).sum(),
              lambda p: g.so3_left_jacobian(p).sum(), lambda p: g.rotation_angle(g.so3_exp(p))):
        gr = jax.jit(jax.grad(f))(z)
        assert np.all(np.isfinite(np.asarray(gr)))
    J = jax.jacfwd(lambda p: g.so3_log(g.so3_exp(p)))(z)
    np.testing.assert_allclose(J, np.eye(3), atol=1e-6)
    # d Exp(phi)/d phi at 0 is hat(e_k)
    dE = jax.jacfwd(g.so3_exp)(z)
    for k in range(3):
        np.testing.assert_allclose(dE[..., k], g.hat(np.eye(3, dtype=dtype)[k]), atol=1e-6)


def test_series_and_closed_form_agree_at_threshold(x64):
    for dtype, tol in ((np.float64, 1e-13), (np.float32, 3e-7)):
        thr = g.small_angle_threshold(dtype)
        axis = np.array([0.6, -0.48, 0.64], dtype)
        lo, hi = (thr * (1 - 1e-4) * axis).astype(dtype), (thr * (1 + 1e-4) * axis).astype(dtype)
        for f in (g.so3_exp, g.so3_left_jacobian):
            jump = np.abs(np.asarray(f(hi), np.float64) - np.asarray(f(lo), np.float64)).max()
            # the true change over the tiny step is ~1e-4 * thr; the branch switch adds < tol
            assert jump < 2e-4 * thr + tol


def test_left_right_jacobians(rng, x64):
    for phi in random_rotation_vectors(rng, 5, 3.0):
        # J_l = int_0^1 Exp(s phi) ds (trapezoid, 20001 points)
        s = np.linspace(0, 1, 20001)
        Jq = np.trapezoid(np.asarray(g.so3_exp(s[:, None] * phi)), s, axis=0)
        np.testing.assert_allclose(g.so3_left_jacobian(phi), Jq, atol=1e-8)
        # defining properties: Exp(phi + d) ~ Exp(J_l d) Exp(phi) ~ Exp(phi) Exp(J_r d)
        d = 1e-6 * rng.normal(size=3)
        lhs = np_rodrigues(phi + d)
        np.testing.assert_allclose(np_rodrigues(g.so3_left_jacobian(phi) @ d) @ np_rodrigues(phi), lhs, atol=1e-11)
        np.testing.assert_allclose(np_rodrigues(phi) @ np_rodrigues(g.so3_right_jacobian(phi) @ d), lhs, atol=1e-11)


def test_quaternion_orders_known_rotation(x64):
    # 90 degrees about z: q = (x, y, z, w) = (0, 0, sin 45, cos 45)
    s = np.sqrt(0.5)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(g.quat_to_rotmat(np.array([0, 0, s, s]), "xyzw"), Rz, atol=1e-15)
    np.testing.assert_allclose(g.quat_to_rotmat(np.array([s, 0, 0, s]), "wxyz"), Rz, atol=1e-15)
    np.testing.assert_allclose(g.rotmat_to_quat(Rz, "xyzw"), [0, 0, s, s], atol=1e-15)
    np.testing.assert_allclose(g.rotmat_to_quat(Rz, "wxyz"), [s, 0, 0, s], atol=1e-15)


def test_quaternion_roundtrip_incl_half_turns(rng, x64):
    phis = np.concatenate([random_rotation_vectors(rng, 40), np.pi * np.eye(3),
                           np.pi * np.array([[1, 1, 0], [0, 1, -1]]) / np.sqrt(2)])
    R = np.asarray(g.so3_exp(phis))
    for order in ("xyzw", "wxyz"):
        q = np.asarray(g.rotmat_to_quat(R, order))
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-14)
        np.testing.assert_allclose(g.quat_to_rotmat(q, order), R, atol=1e-12)
        np.testing.assert_allclose(g.quat_to_rotmat(-q, order), R, atol=1e-12)  # q ~ -q
    # slightly non-unit quaternions (4-decimal files) are normalised
    q = np.asarray(g.rotmat_to_quat(R[:1], "xyzw"))[0] * 1.0004
    np.testing.assert_allclose(g.quat_to_rotmat(q, "xyzw"), R[0], atol=1e-12)


def test_quaternion_bad_input():
    with pytest.raises(ValueError, match="q: quaternion norm"):
        g.quat_to_rotmat(np.array([0.0, 0.0, 0.0, 2.0]), "xyzw")
    with pytest.raises(ValueError, match="q: contains 1 non-finite"):
        g.quat_to_rotmat(np.array([0.0, np.nan, 0.0, 1.0]), "xyzw")
    with pytest.raises(ValueError, match="q: expected shape"):
        g.quat_to_rotmat(np.array([0.0, 0.0, 1.0]), "xyzw")
    with pytest.raises(ValueError, match="order"):
        g.quat_to_rotmat(np.array([0.0, 0.0, 0.0, 1.0]), "ijkw")
    # under jit the norm check cannot run: a zero quaternion gives the identity, never NaN
    R = jax.jit(lambda q: g.quat_to_rotmat(q, "xyzw"))(jnp.zeros(4))
    np.testing.assert_allclose(R, np.eye(3))


# ----------------------------------------------------------------------------- SE(3)

def random_pose(rng, scale=1.0) -> np.ndarray:
    return np.asarray(g.se3(g.so3_exp(random_rotation_vectors(rng, 1)[0]), scale * rng.normal(size=3)))


def test_se3_inverse_compose_apply(rng, x64):
    T1, T2 = random_pose(rng), random_pose(rng)
    X = rng.normal(size=(10, 3))
    np.testing.assert_allclose(g.se3_inverse(T1) @ T1, np.eye(4), atol=1e-14)
    np.testing.assert_allclose(g.se3_inverse(T1), np.linalg.inv(T1), atol=1e-12)
    np.testing.assert_allclose(g.se3_apply(g.se3_compose(T2, T1), X),
                               g.se3_apply(T2, g.se3_apply(T1, X)), atol=1e-12)
    Xh = np.concatenate([X, np.ones((10, 1))], 1)
    np.testing.assert_allclose(g.se3_apply(T1, X), (Xh @ T1.T)[:, :3], atol=1e-13)
    # batched
    Tb = np.stack([T1, T2])
    np.testing.assert_allclose(g.se3_inverse(Tb)[1], np.linalg.inv(T2), atol=1e-12)


def test_relative_pose_from_world_convention(rng, x64):
    pose_A, pose_B = random_pose(rng), random_pose(rng)  # camera-to-world
    X_A = rng.normal(size=(5, 3))
    X_W = g.se3_apply(pose_A, X_A)
    X_B = g.se3_apply(np.linalg.inv(pose_B), X_W)
    T_AB = g.relative_pose_from_world(pose_A, pose_B)
    np.testing.assert_allclose(g.se3_apply(T_AB, X_A), X_B, atol=1e-12)


def test_pose_error(rng, x64):
    T = random_pose(rng)
    dT = np.asarray(g.se3(g.so3_exp(np.deg2rad([3.0, 0, 4.0])), [0.1, 0.0, 0.0]))
    e_R, e_t = g.pose_error(T, T @ dT)
    assert np.isclose(e_R, 5.0, atol=1e-9)
    np.testing.assert_allclose(e_t, np.linalg.norm(T[:3, :3] @ [0.1, 0, 0]), atol=1e-12)


# ----------------------------------------------------------------------------- camera

K_TEST = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1.0]])


def test_project_matches_opencv(rng, x64):
    T = random_pose(rng, 0.2)
    X = rng.uniform([-1, -1, 2], [1, 1, 5], size=(50, 3))
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    ref, _ = cv2.projectPoints(X, rvec, T[:3, 3], K_TEST, None)
    uv, ok = g.project(K_TEST, g.se3_apply(T, X))
    assert ok.all()
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-9)


def test_backproject_roundtrip_and_behind_camera(rng, x64):
    uv = rng.uniform([0, 0], [640, 480], size=(20, 2))
    z = rng.uniform(0.5, 8, size=20)
    X = g.backproject(K_TEST, uv, z)
    np.testing.assert_allclose(X[:, 2], z)
    uv2, ok = g.project(K_TEST, X)
    np.testing.assert_allclose(uv2, uv, atol=1e-10)
    uv3, ok3 = g.project(K_TEST, np.array([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0]]))
    assert not ok3.any() and np.isfinite(uv3).all()


def test_sample_depth_nearest_bilinear_and_invalid(x64):
    H, W = 6, 8
    vv, uu = np.mgrid[0:H, 0:W]
    depth = 1.0 + 0.01 * uu + 0.02 * vv  # linear ramp: bilinear is exact
    pts = np.array([[2.3, 3.6], [0.0, 0.0], [7.0, 5.0], [6.9, 4.2], [-0.6, 1.0], [3.0, 5.6]])
    z, ok = g.sample_depth(depth, pts, "bilinear")
    np.testing.assert_array_equal(ok, [True, True, True, True, False, False])
    np.testing.assert_allclose(z[:4], 1.0 + 0.01 * pts[:4, 0] + 0.02 * pts[:4, 1], atol=1e-12)
    assert z[4] == 0 and z[5] == 0
    zn, okn = g.sample_depth(depth, pts, "nearest")
    np.testing.assert_allclose(zn[0], depth[4, 2])
    # a hole next to the keypoint: bilinear must not mix it in; it falls back to the nearest
    d2 = depth.copy()
    d2[3, 3] = 0.0
    zh, okh = g.sample_depth(d2, np.array([[2.2, 3.1], [2.8, 2.9]]), "bilinear")
    assert okh[0] and np.isclose(zh[0], d2[3, 2])
    assert not okh[1]  # nearest pixel is the hole itself
    # a depth edge: no flying depth between 1 m and 5 m
    d3 = np.where(uu < 4, 1.0, 5.0)
    ze, _ = g.sample_depth(d3, np.array([[3.4, 2.0], [3.6, 2.0]]), "bilinear")
    np.testing.assert_allclose(ze, [1.0, 5.0])
    # NaN / negative depth count as invalid
    d4 = depth.copy()
    d4[1, 1], d4[2, 2] = np.nan, -1.0
    _, ok4 = g.sample_depth(d4, np.array([[1.0, 1.0], [2.0, 2.0]]), "nearest")
    assert not ok4.any()
    with pytest.raises(ValueError, match="mode"):
        g.sample_depth(depth, pts, "cubic")


def plane_depth(K, n, d, H, W):
    """z-depth of the plane n.X = d seen by camera K (pixel grid [H, W])."""
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # z = 1 rays
    return d / (rays @ n)


def test_warp_identity_returns_inputs(rng):
    kpts = rng.uniform([0, 0], [639, 479], size=(30, 2)).astype(np.float32)
    depth = np.full((480, 640), 2.0, np.float32)
    K = K_TEST.astype(np.float32)
    out, ok = g.warp_points(kpts, depth, K, K, np.eye(4, dtype=np.float32))
    assert ok.all() and out.dtype == np.float32
    np.testing.assert_allclose(out, kpts, atol=1e-4)


def test_warp_plane_equals_homography(rng, x64):
    """A plane n.X = d in A under motion (R, t) maps by H = K_B (R + t n^T / d) K_A^-1."""
    H_img, W_img = 480, 640
    n, d = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0]), 3.0
    depth = plane_depth(K_TEST, n, d, H_img, W_img)
    K_B = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    R, t = np_rodrigues([0.05, -0.1, 0.03]), np.array([0.2, -0.05, 0.1])
    T_AB = np.asarray(g.se3(R, t))
    Hom = K_B @ (R + np.outer(t, n) / d) @ np.linalg.inv(K_TEST)
    kpts = rng.uniform([5, 5], [630, 470], size=(100, 2))
    out, ok = g.warp_points(kpts, depth, K_TEST, K_B, T_AB)
    ref = cv2.perspectiveTransform(kpts[None], Hom)[0]
    assert ok.all()
    # bilinear depth on a plane is not exactly linear in 1/z; error stays far below a pixel
    np.testing.assert_allclose(out, ref, atol=2e-3)
    hw, hok = g.warp_points_homography(kpts, Hom)
    assert hok.all()
    np.testing.assert_allclose(hw, ref, atol=1e-9)


def test_warp_invalid_depth_and_behind_camera(x64):
    depth = np.full((480, 640), 2.0)
    depth[100, 200] = 0.0
    kpts = np.array([[200.0, 100.0], [320.0, 240.0]])
    out, ok = g.warp_points(kpts, depth, K_TEST, K_TEST, np.eye(4))
    np.testing.assert_array_equal(ok, [False, True])
    np.testing.assert_allclose(out[0], kpts[0])  # finite placeholder, not NaN
    T_back = np.asarray(g.se3(np.eye(3), [0, 0, -3.0]))  # camera B 3 m in front of the points
    out, ok = g.warp_points(kpts, depth, K_TEST, K_TEST, T_back)
    assert not ok.any() and np.isfinite(out).all()


def test_warp_jit_and_vmap_agree_with_eager(rng):
    kpts = rng.uniform([0, 0], [639, 479], size=(3, 40, 2)).astype(np.float32)
    depth = rng.uniform(1, 4, size=(3, 480, 640)).astype(np.float32)
    T = np.stack([random_pose(rng, 0.1) for _ in range(3)]).astype(np.float32)
    K = K_TEST.astype(np.float32)
    f = jax.jit(jax.vmap(lambda k, d, T_: g.warp_points(k, d, K, K, T_)))
    out_b, ok_b = f(kpts, depth, T)
    for i in range(3):
        out, ok = g.warp_points(kpts[i], depth[i], K, K, T[i])
        np.testing.assert_allclose(out_b[i], out, atol=1e-3)
        np.testing.assert_array_equal(ok_b[i], ok)


def test_warp_bad_input():
    depth = np.ones((48, 64))
    K = K_TEST
    with pytest.raises(ValueError, match="kpts_A: expected shape"):
        g.warp_points(np.zeros((5, 3)), depth, K, K, np.eye(4))
    with pytest.raises(ValueError, match="kpts_A: contains 1 non-finite"):
        g.warp_points(np.array([[1.0, np.nan]]), depth, K, K, np.eye(4))
    with pytest.raises(ValueError, match="K_B: focal"):
        g.warp_points(np.zeros((5, 2)), depth, K, np.diag([0.0, 1, 1]), np.eye(4))
    with pytest.raises(ValueError, match="T_AB: the 3x3 rotation"):
        g.warp_points(np.zeros((5, 2)), depth, K, K, np.diag([2.0, 1, 1, 1]))


def test_fundamental_matrix_epipolar_constraint(rng, x64):
    T_AB = random_pose(rng, 0.3)
    X_A = rng.uniform([-1, -1, 2], [1, 1, 6], size=(30, 3))
    pA, _ = g.project(K_TEST, X_A)
    pB, _ = g.project(K_TEST, g.se3_apply(T_AB, X_A))
    F = np.asarray(g.fundamental_matrix(K_TEST, K_TEST, T_AB))
    hA = np.concatenate([pA, np.ones((30, 1))], 1)
    hB = np.concatenate([pB, np.ones((30, 1))], 1)
    lines = hA @ F.T
    dist = np.abs(np.sum(lines * hB, 1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert dist.max() < 1e-8


# ----------------------------------------------------------------------------- real data

def _tum_pose(line: str) -> np.ndarray:
    v = np.array(line.split(), np.float64)
    return np.asarray(g.se3(g.quat_to_rotmat(v[3:7], "xyzw"), v[:3]))


def test_tum_pair_photometric_consistency(shared_data, x64):
    """Warping real TUM pixels with depth + mocap pose lands on the same intensities.

    The correct convention must beat an inverted relative pose and "no motion" by a wide margin.
    """
    case = shared_data / "tum_fr1_xyz_pairs" / "case_2"
    if not case.is_dir():
        pytest.skip(f"{case} not found")
    img_A = cv2.imread(str(case / "img_prev.png"), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    img_B = cv2.imread(str(case / "img_curr.png"), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    depth_A = cv2.imread(str(case / "dep_prev.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0
    pose_A = _tum_pose((case / "pose_prev.txt").read_text())
    pose_B = _tum_pose((case / "pose_curr.txt").read_text())
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])  # kinect_params.txt
    vv, uu = np.mgrid[20:460:4, 20:620:4]
    kpts = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)

    def photometric_error(T_AB):
        out, ok = g.warp_points(kpts, depth_A, K, K, T_AB, depth_mode="nearest")
        out, ok = np.asarray(out), np.asarray(ok)
        inside = ok & (out[:, 0] > 0) & (out[:, 0] < 639) & (out[:, 1] > 0) & (out[:, 1] < 479)
        src = img_A[kpts[inside, 1].astype(int), kpts[inside, 0].astype(int)]
        dst = cv2.remap(img_B.astype(np.float32), out[inside, 0].astype(np.float32)[None],
                        out[inside, 1].astype(np.float32)[None], cv2.INTER_LINEAR)[0]
        return float(np.median(np.abs(src - dst))), int(inside.sum())

    T_AB = np.asarray(g.relative_pose_from_world(pose_A, pose_B))
    good, n = photometric_error(T_AB)
    inverted, _ = photometric_error(np.linalg.inv(T_AB))
    static, _ = photometric_error(np.eye(4))
    # measured: median |dI| 3.5 (correct) vs 31 (inverted) vs 18 (no motion), 13557 samples
    assert n > 5000
    assert good < 0.5 * static and good < 0.3 * inverted, (good, static, inverted)
    assert good < 8.0
