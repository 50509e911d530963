"""Two-pass matching without a motion estimate (jaxglue.two_pass): geometry from the first
pass's matches, then its epipolar prior."""

from __future__ import annotations

import cv2
import jax
import numpy as np
import pytest

import jaxglue
from jaxglue import geometry as g
from jaxglue.two_pass import TwoPassConfig, fit_fundamental, match_two_pass

SIZE = (480, 640)
K = np.array([[520.0, 0, 320.0], [0, 515.0, 240.0], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def params():
    return jaxglue.load("sift-homog-skip").with_compute_dtype("float32")


def scene(rng, n=150, twins=60, noise=0.35):
    """A 3D scene seen by two cameras (known F), SIFT-like descriptors that differ between the
    views by `noise`, and `twins` look-alikes in B: copies of the descriptor of one of B's true
    keypoints at a random place (repeated texture), which descriptors alone cannot tell apart."""
    T_AB = np.asarray(g.se3(g.so3_exp(np.array([0.02, -0.08, 0.01])), [0.25, 0.02, 0.05]))
    X = rng.uniform([-2, -1.5, 2.5], [2, 1.5, 7], size=(4 * n, 3))
    pA, _ = g.project(K, X)
    pB, _ = g.project(K, g.se3_apply(T_AB, X))
    pA, pB = np.asarray(pA), np.asarray(pB)
    inside = np.all((pA > 5) & (pA < [635, 475]) & (pB > 5) & (pB < [635, 475]), 1)
    pA, pB, zA = pA[inside][:n], pB[inside][:n], X[inside][:n, 2]
    d = rng.gamma(0.6, size=(n, 128))
    dA = d + noise * rng.gamma(0.6, size=d.shape)
    dB = d + noise * rng.gamma(0.6, size=d.shape)
    src = rng.choice(n, twins, replace=False)
    # each look-alike sits 15-30 px from its original, across the original's epipolar line:
    # as close as repeated texture is, and far from the line
    F = np.asarray(g.fundamental_matrix(K, K, T_AB))
    lines = np.concatenate([pA[src], np.ones((twins, 1))], 1) @ F.T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    twin_at = np.clip(pB[src] + rng.choice([-1, 1], (twins, 1)) * rng.uniform(15, 30, (twins, 1)) * normal,
                      2, [637, 477])
    kB = np.concatenate([pB, twin_at]).astype(np.float32)
    eB = np.concatenate([dB, dB[src]]).astype(np.float32)
    # shuffle B so that index i of A is not index i of B
    perm = rng.permutation(len(kB))
    truth = np.argsort(perm)[:n]
    return pA.astype(np.float32), kB[perm], dA.astype(np.float32), eB[perm], truth, src, F, zA.astype(np.float32), T_AB


def line_distance_px(F, pA, pB):
    """|p_B^T F p_A| / |(F p_A)_{1,2}|: pixels from B's point to A's epipolar line."""
    l = np.concatenate([pA, np.ones((len(pA), 1))], 1) @ np.asarray(F, np.float64).T
    return np.abs(np.sum(l[:, :2] * pB, 1) + l[:, 2]) / np.linalg.norm(l[:, :2], axis=1)


def test_two_pass_recovers_the_geometry_and_resolves_look_alikes(params, rng):
    kA, kB, dA, dB, truth, twinned, *_ = scene(rng)
    res, info = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE)
    assert info.second_pass and info.reason == "" and info.geometry == "fundamental" and info.T_AB is None
    assert info.inliers >= 15 and info.first_matches >= info.inliers
    # the fitted F explains the true correspondences to ~1 px
    assert np.median(line_distance_px(info.F_AB, kA, kB[truth])) < 1.0
    correct = lambda m, idx: int(np.sum(m[idx] == truth[idx]))  # noqa: E731
    wrong = lambda m: int(np.sum((m >= 0) & (m != truth)))  # noqa: E731
    first, second = info.first.matches0, res.matches0
    # keypoints with a look-alike: the first pass cannot tell them apart, the line can
    # (measured: 34-40 of 60 right in the first pass, 60 in the second, over 4 seeds)
    assert correct(first, twinned) <= 0.8 * len(twinned)
    assert correct(second, twinned) >= 0.95 * len(twinned)
    assert correct(second, np.arange(len(kA))) > correct(first, np.arange(len(kA)))
    assert wrong(second) <= 3 < wrong(first)
    # the same call twice: the same answer (RANSAC is seeded)
    res2, info2 = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE)
    np.testing.assert_array_equal(res.matches0, res2.matches0)
    np.testing.assert_allclose(info.F_AB, info2.F_AB)
    # with F's own line uncertainty in the band: exact keypoints constrain F to well under a
    # pixel, so the band and the answer stay as they were
    res3, info3 = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE,
                                 config=TwoPassConfig(line_std_scale=2.0))
    assert info3.second_pass and correct(res3.matches0, twinned) >= 0.95 * len(twinned)


def test_two_pass_with_depth_recovers_the_motion_and_gives_a_point_prior(params, rng):
    kA, kB, dA, dB, truth, twinned, _, zA, T_true = scene(rng)
    zB = np.zeros(len(kB), np.float32)  # B's depths unknown: A's are enough for PnP
    res, info = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(zA, zB), K=(K, K))
    assert info.second_pass and info.geometry == "pose" and info.F_AB is None and info.reason == ""
    dR = info.T_AB[:3, :3] @ T_true[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.1
    assert np.linalg.norm(info.T_AB[:3, 3] - T_true[:3, 3]) < 0.01
    assert np.sum(res.matches0[twinned] == truth[twinned]) >= 0.95 * len(twinned)
    assert np.sum((res.matches0 >= 0) & (res.matches0 != truth)) <= 3
    # no depth anywhere: PnP cannot run, F takes over and the reason says so
    res0, info0 = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(0 * zA, None), K=(K, K))
    assert info0.geometry == "fundamental" and "PnP found no pose" in info0.reason
    # the depth arguments are checked
    with pytest.raises(ValueError, match="depth, K: give both"):
        match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(zA, None))
    with pytest.raises(ValueError, match=r"depth\[0\]: expected shape \[\d+\], got \[\d+\]"):
        match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(zA[:-1], None), K=(K, K))
    with pytest.raises(ValueError, match=r"depth\[1\]: expected depths >= 0"):
        match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(zA, zB - 1), K=(K, K))
    with pytest.raises(ValueError, match=r"depth\[1\]: contains 1 non-finite"):
        match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(zA, np.where(np.arange(len(zB)) == 3,
                                                                                       np.nan, zB)), K=(K, K))
    with pytest.raises(ValueError, match=r"K\[1\]"):
        match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(zA, None), K=(K, np.eye(2)))


def test_two_pass_falls_back_to_the_first_pass_and_says_why(params, rng):
    kA, kB, dA, dB, *_ = scene(rng, n=10, twins=5)
    res, info = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE)
    assert not info.second_pass and info.F_AB is None
    assert "min_inliers=15" in info.reason
    np.testing.assert_array_equal(res.matches0, info.first.matches0)
    np.testing.assert_array_equal(res.matches0, jaxglue.match(params, (kA, kB), (dA, dB), image_size=SIZE).matches0)


@pytest.mark.slow  # ~12 s; python -m pytest -m slow
def test_mutual_nn_alone_can_carry_the_geometry(params, rng):
    """RANSAC runs on the first pass's matches and mutual NN together: with no first-pass match
    above first_threshold, mutual NN still gives the second pass its geometry (and without it
    the first pass is the answer, saying why)."""
    kA, kB, dA, dB, *_ = scene(rng, n=60, twins=0)
    strict = dict(first_threshold=0.999)
    _, info = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, config=TwoPassConfig(**strict))
    assert info.first_matches < 15 and info.second_pass and info.geometry == "fundamental"
    assert info.inliers >= 15
    _, alone = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE,
                              config=TwoPassConfig(**strict, with_mutual_nn=False))
    assert not alone.second_pass and "first-pass matches < min_inliers=15" in alone.reason


def test_fundamental_covariance_predicts_the_spread_of_estimated_lines():
    """epipolar_line_std from one estimate's covariance agrees with the spread, over repeated
    noisy draws, of where the estimated lines lie (Monte Carlo; 1 px noise, 40 matches)."""
    from jaxglue.two_pass import epipolar_line_std, fundamental_covariance, transpose_covariance

    rng = np.random.default_rng(3)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.02, 0.1, 0.01]))[0]
    t = np.array([0.3, 0.02, 0.05])
    X = np.c_[rng.uniform(-1.5, 1.5, 40), rng.uniform(-1, 1, 40), rng.uniform(2, 5, 40)]

    def proj(P):
        p = P @ K.T
        return p[:, :2] / p[:, 2:]

    xa, xb = proj(X), proj(X @ R.T + t)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F_true = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    q = np.c_[rng.uniform(0, 640, 20), rng.uniform(0, 480, 20)]
    probes = np.array([[0, 0], [639, 0], [0, 479], [639, 479], [319.5, 239.5]])
    xq = np.c_[q, np.ones(len(q))]
    l0 = xq @ F_true.T
    n0 = np.hypot(l0[:, 0], l0[:, 1])
    off = (probes @ l0[:, :2].T + l0[:, 2]).T
    feet = probes[None] - (off / n0[:, None] ** 2)[..., None] * l0[:, None, :2]
    offsets, pred = [], []
    for trial in range(150):
        a, b = xa + rng.normal(0, 1.0, xa.shape), xb + rng.normal(0, 1.0, xb.shape)
        F = cv2.findFundamentalMat(a, b, cv2.FM_8POINT)[0]
        cov = fundamental_covariance(F, a, b)
        if trial < 10:
            pred.append(epipolar_line_std(F, cov, q, (480, 640)))
        l = xq @ F.T
        offsets.append((np.einsum("npk,nk->np", feet, l[:, :2]) + l[:, 2:3]) / np.hypot(l[:, 0], l[:, 1])[:, None])
        if trial == 0:  # B's lines use the transposed covariance: the same formula on F^T
            assert np.all(np.isfinite(epipolar_line_std(F.T, transpose_covariance(cov), q, (480, 640))))
    spread = np.std(np.array(offsets), 0).max(1)
    ratio = np.median(np.array(pred) / spread[None])
    assert 0.75 < ratio < 1.35, ratio
    assert spread.min() > 3.0  # the test means something: these lines are far from exact
    assert fundamental_covariance(F, a[:8], b[:8]) is None


def test_two_pass_bad_input(params, rng):
    kA, kB, dA, dB, *_ = scene(rng, n=20, twins=0)
    with pytest.raises(ValueError, match="TwoPassConfig.min_inliers"):
        TwoPassConfig(min_inliers=5)
    with pytest.raises(ValueError, match="TwoPassConfig.band_px"):
        TwoPassConfig(band_px=0)
    with pytest.raises(TypeError, match="params"):
        match_two_pass({}, (kA, kB), (dA, dB), image_size=SIZE)
    no_prior = jaxglue.init(jaxglue.MatcherConfig(attention="none"))
    with pytest.raises(ValueError, match="no prior"):
        match_two_pass(no_prior, (kA, kB), (dA, dB), image_size=SIZE)
    with pytest.raises(ValueError, match="pts_A, pts_B"):
        fit_fundamental(kA, kB[:-1])
    F, inl = fit_fundamental(kA[:5], kB[:5])
    assert F is None and not inl.any()


@pytest.mark.slow  # ~15 s; python -m pytest -m slow
def test_a_lower_first_threshold_feeds_ransac_without_changing_the_fallback(params, rng):
    """The first pass runs once at the lower of the two thresholds; re-thresholded, it is what
    jaxglue.match returns at the call's threshold (what a fallback hands back)."""
    from jaxglue.two_pass import _at_threshold

    kA, kB, dA, dB, *_ = scene(rng, n=60, twins=20)
    low = jaxglue.match(params, (kA, kB), (dA, dB), image_size=SIZE, threshold=0.05)
    high = jaxglue.match(params, (kA, kB), (dA, dB), image_size=SIZE, threshold=0.6)
    cut = _at_threshold(low, 0.6)
    for name in ("matches0", "matches1", "matching_scores0", "matching_scores1", "matches", "scores"):
        np.testing.assert_array_equal(getattr(cut, name), getattr(high, name), err_msg=name)
    assert (low.matches0 >= 0).sum() > (high.matches0 >= 0).sum()
    # RANSAC sees the matches above first_threshold; too few at the call's threshold alone
    cfg = TwoPassConfig(first_threshold=0.05, min_inliers=int((high.matches0 >= 0).sum()) + 1)
    _, info = match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, threshold=0.6, config=cfg)
    assert info.first_matches == int((low.matches0 >= 0).sum())
    np.testing.assert_array_equal(info.first.matches0, high.matches0)


def test_a_new_keypoint_count_in_the_same_bucket_compiles_nothing(params):
    """The host-side steps (unit descriptors, back-projection, RANSAC, F's covariance) stay
    NumPy: eager JAX would compile anew for every keypoint and candidate count (~0.3 s each),
    which a SLAM front end pays on every frame."""
    import logging

    class Compiles(logging.Handler):
        def __init__(self):
            super().__init__(logging.DEBUG)
            self.seen = []

        def emit(self, record):
            msg = record.getMessage()
            if msg.startswith("Compiling"):
                self.seen.append(msg[:120])

    def call(pair):
        kA, kB, dA, dB, _, _, _, zA, _ = pair
        match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, config=TwoPassConfig(line_std_scale=1.0))
        match_two_pass(params, (kA, kB), (dA, dB), image_size=SIZE, depth=(zA, None), K=(K, K))

    first, second = (scene(np.random.default_rng(seed), n=n, twins=0) for seed, n in ((0, 60), (1, 53)))
    call(first)  # compiles the bucket's match and priors
    handler, logger = Compiles(), logging.getLogger("jax")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    try:
        with jax.log_compiles():
            call(second)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    assert handler.seen == []
