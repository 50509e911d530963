"""The spatial distribution prior: analytic warps, masking, NumPy reference, real TUM pair."""

from __future__ import annotations

import cv2
import jax
import numpy as np
import pytest

from jaxglue import geometry as g
from jaxglue import prior as P

H_IMG, W_IMG = 480, 640
SIZE = (H_IMG, W_IMG)
K = np.array([[520.0, 0, 320.0], [0, 515.0, 240.0], [0, 0, 1.0]])


def np_cross_sqdist(pred, valid, other, size):
    """Loop-based NumPy reference of the normalised cross prior."""
    h, w = size
    out = np.zeros((len(pred), len(other)))
    for i in range(len(pred)):
        if not valid[i]:
            continue
        for j in range(len(other)):
            out[i, j] = ((pred[i, 0] - other[j, 0]) / w) ** 2 + ((pred[i, 1] - other[j, 1]) / h) ** 2
    return out


def assert_priors_close(a: P.Prior, b: P.Prior, atol: float) -> None:
    """Every field (None in both or close) and the squared distances derived from them."""
    for name in P.Prior._fields:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=1e-5, atol=atol,
                                       err_msg=name)  # pixels: float32 rounding at 512 px is 3e-5
    for name in ("d2_AB", "d2_BA", "d2_AA", "d2_BB"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, err_msg=name)


def plane_depth(Kc, n, d, size):
    vv, uu = np.mgrid[0:size[0], 0:size[1]].astype(np.float64)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(Kc).T
    return d / (rays @ n)


def plane_pair(rng, n_pts=60):
    """A tilted plane seen from two cameras; kpts_B are the exact images of kpts_A."""
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    d = 3.0
    R = np.asarray(g.so3_exp(np.array([0.04, -0.08, 0.02])))
    t = np.array([0.15, -0.04, 0.08])
    T_AB = np.asarray(g.se3(R, t))
    depth_A = plane_depth(K, n, d, SIZE)
    n_B = R @ n
    depth_B = plane_depth(K, n_B, d + n_B @ t, SIZE)
    Hom = K @ (R + np.outer(t, n) / d) @ np.linalg.inv(K)
    kpts_A = rng.uniform([40, 40], [600, 440], size=(n_pts, 2))
    kpts_B = cv2.perspectiveTransform(kpts_A[None], Hom)[0]
    return kpts_A, kpts_B, depth_A, depth_B, T_AB, Hom


def test_identity_motion_gives_self_distances(rng):
    kpts = rng.uniform([0, 0], [639, 479], size=(50, 2)).astype(np.float32)
    depth = np.full(SIZE, 2.5, np.float32)
    pr = P.prior_from_depth(kpts, kpts, depth, depth, K.astype(np.float32), K.astype(np.float32),
                            np.eye(4, dtype=np.float32))
    assert pr.d2_AB.dtype == np.float32 and pr.d2_AB.shape == (50, 50)
    assert pr.valid_A.all() and pr.valid_B.all()
    np.testing.assert_allclose(np.diag(pr.d2_AB), 0, atol=1e-9)
    np.testing.assert_allclose(pr.d2_AB, pr.d2_AA, atol=1e-6)
    np.testing.assert_allclose(pr.d2_BA, pr.d2_BB, atol=1e-6)


def test_cross_sqdist_matches_numpy_reference_and_units(rng, x64):
    pred = rng.uniform(-50, 700, size=(12, 2))
    other = rng.uniform(0, 640, size=(9, 2))
    valid = rng.uniform(size=12) > 0.3
    d2 = np.asarray(P.cross_sqdist(pred, valid, other, SIZE))
    np.testing.assert_allclose(d2, np_cross_sqdist(pred, valid, other, SIZE), atol=1e-15)
    # normalised units: W/10 horizontally or H/10 vertically is 0.01
    a = np.array([[100.0, 100.0]])
    np.testing.assert_allclose(P.cross_sqdist(a, np.array([True]), a + [W_IMG / 10, 0], SIZE), [[0.01]])
    np.testing.assert_allclose(P.cross_sqdist(a, np.array([True]), a + [0, H_IMG / 10], SIZE), [[0.01]])
    s = np.asarray(P.self_sqdist(other, SIZE))
    np.testing.assert_allclose(s, s.T)
    np.testing.assert_allclose(np.diag(s), 0)


def test_plane_under_known_motion_both_directions(rng, x64):
    kpts_A, kpts_B, depth_A, depth_B, T_AB, Hom = plane_pair(rng)
    pr = P.prior_from_depth(kpts_A, kpts_B, depth_A, depth_B, K, K, T_AB)
    assert pr.valid_A.all() and pr.valid_B.all()
    # true correspondences are at (numerically) zero distance, and the row minimum
    px2 = (1.0 / W_IMG) ** 2  # (1 px)^2 in normalised units, roughly
    assert np.diag(pr.d2_AB).max() < 1e-4 * px2 and np.diag(pr.d2_BA).max() < 1e-4 * px2
    np.testing.assert_array_equal(np.argmin(pr.d2_AB, 1), np.arange(len(kpts_A)))
    np.testing.assert_array_equal(np.argmin(pr.d2_BA, 1), np.arange(len(kpts_A)))
    # the homography prior of the same plane agrees
    ph = P.prior_from_homography(kpts_A, kpts_B, Hom, SIZE, SIZE)
    np.testing.assert_allclose(ph.d2_AB, pr.d2_AB, atol=1e-8)
    np.testing.assert_allclose(ph.d2_BA, pr.d2_BA, atol=1e-8)


def test_invalid_depth_rows_are_uninformative(rng, x64):
    kpts_A, kpts_B, depth_A, depth_B, T_AB, _ = plane_pair(rng, 20)
    holes = np.array([3, 7, 11])
    for i in holes:  # knock out the depth around those keypoints
        u, v = np.round(kpts_A[i]).astype(int)
        depth_A[v - 2:v + 3, u - 2:u + 3] = 0.0
    pr = P.prior_from_depth(kpts_A, kpts_B, depth_A, depth_B, K, K, T_AB)
    valid = np.asarray(pr.valid_A)
    assert not valid[holes].any() and valid.sum() == 17
    d2 = np.asarray(pr.d2_AB)
    np.testing.assert_array_equal(d2[holes], 0.0)  # constant over j: softmax ignores it
    assert (d2[valid].max(1) > 0).all()
    # softmax over j of an uninformative row equals the plain softmax of the logits
    logits = rng.normal(size=(20, 20))
    att = np.asarray(jax.nn.softmax(logits - d2 / 0.1, -1))
    np.testing.assert_allclose(att[holes], jax.nn.softmax(logits[holes], -1), atol=1e-12)
    # a motion that puts all of A's points behind camera B invalidates every A row
    # (the inverse motion moves B's points 10 m in front of A: those rows stay valid)
    T_behind = np.asarray(g.se3(np.eye(3), [0.0, 0.0, -10.0]))
    pb = P.prior_from_depth(kpts_A, kpts_B, depth_A, depth_B, K, K, T_behind)
    assert not np.asarray(pb.valid_A).any() and np.asarray(pb.valid_B).all()
    assert np.all(np.asarray(pb.d2_AB) == 0) and np.isfinite(pb.d2_BA).all()


def test_depth_only_in_A(rng, x64):
    kpts_A, kpts_B, depth_A, _, T_AB, _ = plane_pair(rng, 10)
    pr = P.prior_from_depth(kpts_A, kpts_B, depth_A, None, K, K, T_AB, size_B=SIZE)
    assert pr.valid_A.all() and not pr.valid_B.any()
    np.testing.assert_array_equal(pr.d2_BA, 0.0)
    with pytest.raises(ValueError, match="size_B: required"):
        P.prior_from_depth(kpts_A, kpts_B, depth_A, None, K, K, T_AB)


def synthetic_scene(rng, T_AB, n=80):
    X_A = rng.uniform([-2, -1.5, 2], [2, 1.5, 8], size=(n, 3))
    pA, _ = g.project(K, X_A)
    pB, _ = g.project(K, g.se3_apply(T_AB, X_A))
    return np.asarray(pA), np.asarray(pB)


def test_epipolar_prior_zero_for_true_correspondences(rng, x64):
    T_AB = np.asarray(g.se3(g.so3_exp(np.array([0.05, 0.1, -0.03])), [0.3, 0.05, 0.1]))
    kpts_A, kpts_B = synthetic_scene(rng, T_AB)
    pr = P.prior_from_epipolar(kpts_A, kpts_B, K, K, T_AB, SIZE, SIZE)
    assert pr.valid_A.all() and pr.valid_B.all()
    assert np.diag(pr.d2_AB).max() < 1e-16 and np.diag(pr.d2_BA).max() < 1e-16
    off = np.asarray(pr.d2_AB)[~np.eye(len(kpts_A), dtype=bool)]
    assert np.median(off) > 1e-3  # other points are generally off the line
    # line distance in normalised units equals a NumPy point-to-line computation
    F = np.asarray(g.fundamental_matrix(K, K, T_AB))
    l = np.concatenate([kpts_A[:1], [[1.0]]], 1) @ F.T
    a, b, c = l[0]
    xs, ys = kpts_B[:, 0] / W_IMG, kpts_B[:, 1] / H_IMG
    ref = (a * W_IMG * xs + b * H_IMG * ys + c) ** 2 / ((a * W_IMG) ** 2 + (b * H_IMG) ** 2)
    np.testing.assert_allclose(pr.d2_AB[0], ref, rtol=1e-9, atol=1e-20)


def test_fundamental_prior_is_the_epipolar_prior_as_a_band(rng, x64):
    """From F alone (any scale), the same lines as prior_from_epipolar; the metric is scaled so
    that a keypoint band_px pixels across its line has d2 = METRIC_SCALE (one standard deviation,
    as a covariance metric encodes it)."""
    from jaxglue.uncertainty import METRIC_SCALE
    T_AB = np.asarray(g.se3(g.so3_exp(np.array([0.05, 0.1, -0.03])), [0.3, 0.05, 0.1]))
    kpts_A, kpts_B = synthetic_scene(rng, T_AB)
    F = -7.5 * np.asarray(g.fundamental_matrix(K, K, T_AB))  # the scale must not matter
    band = 3.0
    fp = P.prior_from_fundamental(kpts_A, kpts_B, F, SIZE, SIZE, band_px=band)
    ep = P.prior_from_epipolar(kpts_A, kpts_B, K, K, T_AB, SIZE, SIZE)
    assert fp.valid_A.all() and fp.valid_B.all()
    np.testing.assert_allclose(fp.pred_AB, ep.pred_AB, atol=1e-6)
    np.testing.assert_allclose(fp.pred_BA, ep.pred_BA, atol=1e-6)
    assert np.diag(fp.d2_AB).max() < 1e-14 and np.diag(fp.d2_BA).max() < 1e-14
    # move B's keypoint 0 band_px pixels along the pixel-space normal of A's keypoint 0's line
    l = np.asarray(F) @ np.array([*kpts_A[0], 1.0])
    m = l[:2] / np.linalg.norm(l[:2])
    moved = kpts_B.copy()
    moved[0] = kpts_B[0] + band * m
    fp2 = P.prior_from_fundamental(kpts_A, moved, F, SIZE, SIZE, band_px=band)
    np.testing.assert_allclose(fp2.d2_AB[0, 0], METRIC_SCALE, rtol=1e-6)
    # d2 of the band is the epipolar d2 over (std in normalised units)^2, times METRIC_SCALE
    ratio = np.asarray(fp.d2_AB)[0] / np.maximum(np.asarray(ep.d2_AB)[0], 1e-30)
    assert np.ptp(ratio[np.asarray(ep.d2_AB)[0] > 1e-8]) < 1e-6 * ratio.max()
    # a line's own uncertainty adds in quadrature: band 3 px with line std 4 px is a 5-px band
    std_A = np.zeros(len(kpts_A))
    std_A[0] = 4.0
    fp3 = P.prior_from_fundamental(kpts_A, moved, F, SIZE, SIZE, band_px=band,
                                   line_std_px=(std_A, np.zeros(len(kpts_B))))
    np.testing.assert_allclose(fp3.d2_AB[0, 0], METRIC_SCALE * (band / 5.0) ** 2, rtol=1e-6)
    np.testing.assert_allclose(fp3.d2_AB[1:], fp2.d2_AB[1:], rtol=1e-6)


def test_fundamental_prior_bad_input():
    kp = np.array([[10.0, 10.0], [100.0, 50.0]])
    F = np.asarray(g.fundamental_matrix(K, K, g.se3(np.eye(3), [0.2, 0, 0])))
    with pytest.raises(ValueError, match=r"F_AB: expected a \[3, 3\]"):
        P.prior_from_fundamental(kp, kp, F[:2], SIZE, SIZE)
    with pytest.raises(ValueError, match="F_AB: contains NaN"):
        P.prior_from_fundamental(kp, kp, np.full((3, 3), np.nan), SIZE, SIZE)
    with pytest.raises(ValueError, match="F_AB: is all zeros"):
        P.prior_from_fundamental(kp, kp, np.zeros((3, 3)), SIZE, SIZE)
    with pytest.raises(ValueError, match="band_px"):
        P.prior_from_fundamental(kp, kp, F, SIZE, SIZE, band_px=0.0)
    with pytest.raises(ValueError, match="kpts_B"):
        P.prior_from_fundamental(kp, kp[:, :1], F, SIZE, SIZE)
    with pytest.raises(ValueError, match=r"line_std_px\[1\]: expected shape"):
        P.prior_from_fundamental(kp, kp, F, SIZE, SIZE, line_std_px=(np.zeros(2), np.zeros(3)))
    with pytest.raises(ValueError, match=r"line_std_px\[0\]: expected standard deviations >= 0"):
        P.prior_from_fundamental(kp, kp, F, SIZE, SIZE, line_std_px=(-np.ones(2), np.zeros(2)))
    with pytest.raises(ValueError, match="line_std_px: expected"):
        P.prior_from_fundamental(kp, kp, F, SIZE, SIZE, line_std_px=np.zeros(2))


def test_epipolar_prior_pure_rotation_falls_back_to_homography(rng, x64):
    T_AB = np.asarray(g.se3(g.so3_exp(np.array([0.05, 0.1, -0.03])), np.zeros(3)))
    kpts_A, kpts_B = synthetic_scene(rng, T_AB)
    pr = P.prior_from_epipolar(kpts_A, kpts_B, K, K, T_AB, SIZE, SIZE)
    assert pr.valid_A.all() and np.isfinite(pr.d2_AB).all()
    assert np.diag(pr.d2_AB).max() < 1e-16
    np.testing.assert_array_equal(np.argmin(pr.d2_AB, 1), np.arange(len(kpts_A)))


def test_homography_prior_line_at_infinity(x64):
    Hom = np.array([[1.0, 0, 0], [0, 1, 0], [-0.01, 0, 1]])  # w = 1 - 0.01 u
    kpts = np.array([[10.0, 10.0], [150.0, 20.0]])  # the second maps beyond infinity
    pr = P.prior_from_homography(kpts, kpts, Hom, SIZE, SIZE)
    np.testing.assert_array_equal(pr.valid_A, [True, False])
    np.testing.assert_array_equal(pr.d2_AB[1], 0.0)
    assert np.isfinite(pr.d2_AB).all() and np.isfinite(pr.d2_BA).all()
    with pytest.raises(ValueError, match="H_AB: homography is singular"):
        P.prior_from_homography(kpts, kpts, np.zeros((3, 3)), SIZE, SIZE)


def test_jit_vmap_and_prior_from_warps_agree(rng):
    pairs = [plane_pair(rng, 30) for _ in range(3)]
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    kA, kB, dA, dB, T = (np.stack([f32(p[i]) for p in pairs]) for i in range(5))
    Kf = f32(K)
    batched = jax.jit(jax.vmap(lambda a, b, da, db, t: P.prior_from_depth(a, b, da, db, Kf, Kf, t, SIZE, SIZE)))
    out = batched(kA, kB, dA, dB, T)
    for i in range(3):
        one = P.prior_from_depth(kA[i], kB[i], dA[i], dB[i], Kf, Kf, T[i])
        assert_priors_close(one, jax.tree.map(lambda x: x[i], out), 1e-6)
        # the same prior from precomputed warps
        wA, vA = g.warp_points(kA[i], dA[i], Kf, Kf, T[i])
        wB, vB = g.warp_points(kB[i], dB[i], Kf, Kf, g.se3_inverse(T[i]))
        pw = P.prior_from_warps(kA[i], kB[i], wA, vA, wB, vB, SIZE, SIZE)
        assert_priors_close(one, pw, 1e-6)


def test_prior_is_a_pytree():
    pr = P.prior_from_homography(np.zeros((3, 2)) + 5, np.zeros((4, 2)) + 5, np.eye(3), SIZE, SIZE)
    leaves = jax.tree.leaves(pr)
    assert len(leaves) == 8  # kpts, predictions, validity and sizes of both sides (no metric)
    doubled = jax.tree.map(lambda x: x * 2 if x.dtype != bool else x, pr)
    assert isinstance(doubled, P.Prior)


def test_prior_bad_input(rng):
    kp = rng.uniform(0, 400, size=(5, 2))
    depth = np.ones(SIZE)
    with pytest.raises(ValueError, match="kpts_A: empty set of keypoints"):
        P.prior_from_depth(np.zeros((0, 2)), kp, depth, depth, K, K, np.eye(4))
    with pytest.raises(ValueError, match="kpts_B: empty set of keypoints"):
        P.prior_from_homography(kp, np.zeros((0, 2)), np.eye(3), SIZE, SIZE)
    with pytest.raises(ValueError, match="kpts_B: expected shape"):
        P.prior_from_epipolar(kp, kp[:, :1], K, K, np.eye(4), SIZE, SIZE)
    bad = kp.copy()
    bad[2, 0] = np.inf
    with pytest.raises(ValueError, match="kpts_A: contains 1 non-finite"):
        P.prior_from_depth(bad, kp, depth, depth, K, K, np.eye(4))
    with pytest.raises(ValueError, match="kpts_A: expected a floating-point"):
        P.prior_from_homography(kp.astype(int), kp, np.eye(3), SIZE, SIZE)
    with pytest.raises(ValueError, match=r"size_B: image size \(H, W\) must be two positive"):
        P.prior_from_homography(kp, kp, np.eye(3), SIZE, (0, 640))
    with pytest.raises(ValueError, match="size_A: expected shape"):
        P.prior_from_homography(kp, kp, np.eye(3), (480, 640, 3), SIZE)
    with pytest.raises(ValueError, match="T_AB"):
        P.prior_from_depth(kp, kp, depth, depth, K, K, np.ones((4, 4)))
    with pytest.raises(ValueError, match="K_A"):
        P.prior_from_epipolar(kp, kp, np.eye(4), K, np.eye(4), SIZE, SIZE)
    with pytest.raises(ValueError, match="depth_A: expected float z-depth in metres, got dtype uint16"):
        P.prior_from_depth(kp, kp, np.full(SIZE, 5000, np.uint16), depth, K, K, np.eye(4))
    with pytest.raises(ValueError, match="depth_B: depth values up to 5000 m look like raw sensor units"):
        P.prior_from_depth(kp, kp, depth, np.full(SIZE, 5000.0), K, K, np.eye(4))


def test_infinite_depth_is_an_invalid_pixel_not_a_unit_error(rng):
    """+inf (what several drivers write for "no return"), -inf and NaN depth are masked like 0;
    a finite value in raw sensor units is still named."""
    kp = rng.uniform(20, 300, size=(6, 2))
    depth = np.full(SIZE, 2.0)
    holes = depth.copy()
    for k, v in zip(range(3), (np.inf, -np.inf, np.nan)):
        x, y = np.round(kp[k]).astype(int)
        holes[y - 1:y + 2, x - 1:x + 2] = v
    ref = P.prior_from_depth(kp, kp, depth, depth, K, K, np.eye(4))
    pr = P.prior_from_depth(kp, kp, holes, depth, K, K, np.eye(4))
    np.testing.assert_array_equal(np.asarray(pr.valid_A), [False, False, False, True, True, True])
    np.testing.assert_allclose(np.asarray(pr.pred_AB)[3:], np.asarray(ref.pred_AB)[3:], atol=1e-4)
    with pytest.raises(ValueError, match="depth_A: depth values up to 5000 m look like raw sensor units"):
        P.prior_from_depth(kp, kp, np.where(np.isfinite(holes), 5000.0, holes), depth, K, K, np.eye(4))


def test_real_tum_pair_prior_ranks_verified_matches_first(shared_data, x64):
    """fr1/xyz pair with mocap pose: the prior puts RANSAC-verified SIFT matches nearest."""
    case = shared_data / "tum_fr1_xyz_pairs" / "case_1"
    if not case.is_dir():
        pytest.skip(f"{case} not found")
    img_A = cv2.imread(str(case / "img_prev.png"), cv2.IMREAD_GRAYSCALE)
    img_B = cv2.imread(str(case / "img_curr.png"), cv2.IMREAD_GRAYSCALE)
    depth_A = cv2.imread(str(case / "dep_prev.png"), cv2.IMREAD_UNCHANGED) / 5000.0
    depth_B = cv2.imread(str(case / "dep_curr.png"), cv2.IMREAD_UNCHANGED) / 5000.0

    def pose(name):
        v = np.array((case / name).read_text().split(), np.float64)
        return np.asarray(g.se3(g.quat_to_rotmat(v[3:7], "xyzw"), v[:3]))

    T_AB = np.asarray(g.relative_pose_from_world(pose("pose_prev.txt"), pose("pose_curr.txt")))
    Kk = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    sift = cv2.SIFT_create(nfeatures=500)
    kA, dA = sift.detectAndCompute(img_A, None)
    kB, dB = sift.detectAndCompute(img_B, None)
    pA = np.array([k.pt for k in kA])
    pB = np.array([k.pt for k in kB])
    m = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(dA, dB)
    ia, ib = np.array([x.queryIdx for x in m]), np.array([x.trainIdx for x in m])
    _, inl = cv2.findFundamentalMat(pA[ia], pB[ib], cv2.FM_RANSAC, 1.0, 0.999)
    ia, ib = ia[inl.ravel() > 0], ib[inl.ravel() > 0]
    pr = P.prior_from_depth(pA, pB, depth_A, depth_B, Kk, Kk, T_AB)
    d2 = np.asarray(pr.d2_AB)
    ok = np.asarray(pr.valid_A)[ia]
    assert len(ia) > 100 and ok.mean() > 0.8
    # rank of the verified match within its prior row (0 = the nearest predicted keypoint)
    rank = np.array([(d2[i] < d2[i, j]).sum() for i, j in zip(ia[ok], ib[ok])])
    err_px = np.sqrt(d2[ia[ok], ib[ok]]) * W_IMG  # ~px (normalised distance x width)
    print(f"verified matches {len(ia)}, rank median {np.median(rank)}, rank<5 {np.mean(rank < 5):.2f}, "
          f"error median {np.median(err_px):.2f} px")
    assert np.median(rank) <= 1 and np.mean(rank < 5) > 0.8, np.percentile(rank, [50, 80, 95])
    assert np.median(err_px) < 6.0, np.median(err_px)


def test_assignment_log_prior_matches_numpy_reference(rng):
    """The score-level prior: a Student-t log-density of the (Mahalanobis) distance, averaged
    over the two directions where both carry a prediction, 0 where neither does."""
    from jaxglue.uncertainty import METRIC_SCALE
    B, N, M, w, nu = 2, 7, 5, 0.3, 2.5
    d2_AB = rng.uniform(0, 0.05, (B, N, M)).astype(np.float32)
    d2_BA = rng.uniform(0, 0.05, (B, M, N)).astype(np.float32)
    vA, vB = rng.random((B, N)) < 0.6, rng.random((B, M)) < 0.6
    d2_AB[~vA] = 0.0  # cross_sqdist's invalid rows
    d2_BA[~vB] = 0.0
    out = np.asarray(P.assignment_log_prior(d2_AB, vA, d2_BA, vB, w, nu))
    want = np.zeros((B, N, M))
    for b in range(B):
        for i in range(N):
            for j in range(M):
                terms = ([nu * np.log1p(d2_AB[b, i, j] / METRIC_SCALE / nu)] if vA[b, i] else []) + \
                        ([nu * np.log1p(d2_BA[b, j, i] / METRIC_SCALE / nu)] if vB[b, j] else [])
                want[b, i, j] = -w * np.mean(terms) if terms else 0.0
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-6)
    assert out.shape == (B, N, M) and np.all(out <= 0)
    # near the prediction it is the Gaussian log-density -w * m2, far away it grows like a log
    tiny = np.full((1, 1, 1), 1e-3 * METRIC_SCALE, np.float32)
    one = np.ones((1, 1), bool)
    near = float(P.assignment_log_prior(tiny, one, tiny, one, 1.0, 4.0)[0, 0, 0])
    np.testing.assert_allclose(near, -1e-3, rtol=1e-3)
    far = [float(P.assignment_log_prior(np.full((1, 1, 1), s * METRIC_SCALE, np.float32), one,
                                        np.full((1, 1, 1), s * METRIC_SCALE, np.float32), one, 1.0, 4.0)[0, 0, 0])
           for s in (1e2, 1e4)]
    assert -far[1] < 3 * -far[0]  # 100x the squared distance costs < 3x the log-likelihood
    with pytest.raises(AssertionError):
        P.assignment_log_prior(d2_AB, vA, d2_AB, vB, w, nu)  # d2_BA must be [B, M, N]

