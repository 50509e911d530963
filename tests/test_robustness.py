"""Numerics and inputs that never hide a failure: the scaling Sinkhorn's gradient at wide score
spreads, far priors against padding, NaN inside the model as an error, strict value checks in
match / match_batch, and property-based fuzzing of match and the prior builders."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxglue
from jaxglue import attention, prior as priors
from jaxglue.prior import Prior
from jaxglue.sinkhorn import log_optimal_transport, optimal_transport_scaling, scaling_is_safe

SMALL = jaxglue.MatcherConfig(descriptor_dim=16, model_dim=16, layers=1, sinkhorn_iterations=10)
SIZE = (120, 160)


@pytest.fixture(scope="module")
def params():
    return jaxglue.init(SMALL, 0)


# ----------------------------------------------------------------------------- Sinkhorn

@pytest.mark.parametrize("spread", [1.0, 30.0, 60.0, 300.0, 3e3, 1e4])
def test_scaling_sinkhorn_gradient_is_finite_and_exact_at_any_spread(spread):
    rng = np.random.default_rng(0)
    S = jnp.asarray(rng.normal(size=(2, 24, 20)).astype(np.float32) * spread)
    m0 = jnp.asarray(np.arange(24) < np.array([[24], [17]]))
    m1 = jnp.asarray(np.arange(20) < np.array([[20], [13]]))
    W = jnp.asarray(rng.uniform(size=(2, 25, 21)).astype(np.float32))
    ok = jnp.asarray(np.concatenate([m0, np.ones((2, 1), bool)], 1)[:, :, None]
                     & np.concatenate([m1, np.ones((2, 1), bool)], 1)[:, None, :])

    def loss(fn, s, a):
        return jnp.sum(jnp.where(ok, W * fn(s, a, 40, m0, m1), 0.0))

    (vs, gs) = jax.value_and_grad(lambda s, a: loss(optimal_transport_scaling, s, a), (0, 1))(S, 1.0)
    (vl, gl) = jax.value_and_grad(lambda s, a: loss(log_optimal_transport, s, a), (0, 1))(S, 1.0)
    assert np.isfinite(vs) and all(np.all(np.isfinite(g)) for g in gs)
    scale = max(1.0, float(jnp.max(jnp.abs(gl[0]))))
    np.testing.assert_allclose(gs[0], gl[0], atol=2e-3 * scale)
    np.testing.assert_allclose(float(gs[1]), float(gl[1]), rtol=1e-3, atol=1e-2)
    # ordinary spreads stay in the fast scaling domain, wide ones fall back
    assert bool(scaling_is_safe(S, 1.0, 40, m0, m1)) == (spread <= 60)


_GRAD = jax.jit(jax.value_and_grad(lambda s, a, w: jnp.sum(w * optimal_transport_scaling(s, a, 30)), (0, 1)))


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.sampled_from(["normal", "diagonal", "rank1"]), st.floats(0.0, 4.0), st.floats(-5.0, 5.0),
       st.integers(0, 2 ** 31 - 1))
def test_fuzz_scaling_sinkhorn_value_and_gradient_are_finite(kind, log_spread, alpha, seed):
    rng = np.random.default_rng(seed)
    M, N = 24, 20
    S = {"normal": lambda: rng.normal(size=(M, N)),
         "diagonal": lambda: rng.normal(size=(M, N)) * 0.2 + np.eye(M, N) * 3,
         "rank1": lambda: np.outer(rng.normal(size=M), rng.normal(size=N))}[kind]()
    spread = 10.0 ** log_spread
    W = jnp.asarray(rng.uniform(size=(M + 1, N + 1)).astype(np.float32))
    v, (gs, ga) = _GRAD(jnp.asarray((S * spread).astype(np.float32)), jnp.float32(alpha * spread ** 0.5), W)
    assert np.isfinite(v) and np.all(np.isfinite(gs)) and np.isfinite(ga)


# ----------------------------------------------------------------------------- attention

def test_a_far_prior_never_lets_padding_win():
    rng = np.random.default_rng(1)
    B, H, N, M, dh = 1, 1, 3, 6, 4
    q = jnp.asarray(rng.normal(size=(B, H, N, dh)).astype(np.float32))
    k = jnp.asarray(rng.normal(size=(B, H, M, dh)).astype(np.float32))
    v = jnp.asarray(rng.normal(size=(B, H, M, dh)).astype(np.float32))
    key_mask = jnp.asarray(np.arange(M) < 4)[None]  # keys 4, 5 are padding
    for far in (1e3, 1e12, np.inf):
        d2 = jnp.full((B, N, M), far, jnp.float32).at[:, :, 0].set(far / 2)
        msg, alpha = attention.attend(q, k, v, key_mask, "probabilistic", d2, None, 1e-3)
        assert np.all(np.isfinite(alpha)) and np.all(np.isfinite(msg))
        np.testing.assert_array_equal(np.asarray(alpha)[..., 4:], 0.0)
        np.testing.assert_allclose(np.asarray(alpha).sum(-1), 1.0, rtol=1e-5)


def test_a_query_without_keys_has_zero_message_and_finite_gradient():
    rng = np.random.default_rng(2)
    q = jnp.asarray(rng.normal(size=(1, 1, 3, 4)).astype(np.float32))
    kv = jnp.asarray(rng.normal(size=(1, 1, 5, 4)).astype(np.float32))
    none = jnp.zeros((1, 5), bool)
    msg, alpha = attention.attend(q, kv, kv, none)
    assert np.all(np.asarray(msg) == 0) and np.all(np.asarray(alpha) == 0)
    g = jax.grad(lambda q: jnp.sum(attention.attend(q, kv, kv, none)[0]))(q)
    assert np.all(np.isfinite(g))


# ----------------------------------------------------------------------------- match inputs

def make_pair(rng, nA=30, nB=25, scale=1.0):
    kA = rng.uniform(0, [SIZE[1] - 1, SIZE[0] - 1], (nA, 2)).astype(np.float32)
    kB = rng.uniform(0, [SIZE[1] - 1, SIZE[0] - 1], (nB, 2)).astype(np.float32)
    dA = (rng.normal(size=(nA, 16)) * scale).astype(np.float32)
    dB = (rng.normal(size=(nB, 16)) * scale).astype(np.float32)
    return kA, kB, dA, dB


def test_bad_values_are_errors_naming_the_argument(params):
    rng = np.random.default_rng(3)
    kA, kB, dA, dB = make_pair(rng)
    ok = jaxglue.match(params, (kA, kB), (dA, dB), None, image_size=SIZE)
    assert ok.matches0.shape == (30,)
    for size in (0.5, (0.5, 100), (120.5, 160), (0, 160), "big"):
        with pytest.raises(ValueError, match="image_size"):
            jaxglue.match(params, (kA, kB), (dA, dB), None, image_size=size)
    with pytest.raises(ValueError, match=r"kpts\[0\]: expected real numbers"):
        jaxglue.match(params, (kA.astype(str), kB), (dA, dB), None, image_size=SIZE)
    with pytest.raises(ValueError, match=r"kpts\[1\]: expected real numbers"):
        jaxglue.match(params, (kA, kB.astype(np.complex64)), (dA, dB), None, image_size=SIZE)
    with pytest.raises(ValueError, match=r"desc\[0\]: expected real numbers"):
        jaxglue.match(params, (kA, kB), (dA.astype(str), dB), None, image_size=SIZE)
    pr = priors.prior_from_homography(kA, kB, np.eye(3), SIZE, SIZE)
    bad = pr._replace(pred_AB=np.asarray(pr.pred_AB).copy())
    bad.pred_AB[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"prior.pred_AB: contains 1 non-finite"):
        jaxglue.match(params, (kA, kB), (dA, dB), bad, image_size=SIZE)
    with pytest.raises(ValueError, match=r"prior.valid_B: expected a bool array"):
        jaxglue.match(params, (kA, kB), (dA, dB), pr._replace(valid_B=np.ones(len(kB))), image_size=SIZE)


@pytest.fixture(scope="module")
def raw_params():
    """A model that uses descriptors as given (descriptor_norm="none"), so huge ones overflow."""
    return jaxglue.init(dataclasses.replace(SMALL, descriptor_norm="none"), 0)


def test_nan_inside_the_model_is_an_error_not_no_matches(params, raw_params):
    rng = np.random.default_rng(4)
    kA, kB, dA, dB = make_pair(rng, scale=1e19)  # finite, but their products overflow float32
    with pytest.raises(ValueError, match=r"log assignment is not finite.*max \|descriptor\| = 3.3e\+19 \(far beyond.*normalise"):
        jaxglue.match(raw_params, (kA, kB), (dA, dB), None, image_size=SIZE)
    # a model that normalises (the default) turns the same descriptors into unit vectors first
    a = jaxglue.match(params, (kA, kB), (dA, dB), None, image_size=SIZE)
    b = jaxglue.match(params, (kA, kB), (dA / 1e19, dB / 1e19), None, image_size=SIZE)
    np.testing.assert_array_equal(a.matches0, b.matches0)


def _batch(params, rng, B=2):
    pairs = [make_pair(rng) for _ in range(B)]
    padded = [jaxglue.api.pad_pair(params, (a, b), (c, d), None, image_size=SIZE)[0] for a, b, c, d in pairs]
    return jax.tree.map(lambda *x: np.concatenate(x), *padded)


def test_match_batch_validates_values_like_match(params, raw_params):
    rng = np.random.default_rng(5)
    batch = _batch(params, rng)
    out = jaxglue.match_batch(params, batch)
    assert np.asarray(out.matches0).shape == batch.mask0.shape
    desc = batch.desc0.copy()
    desc[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match=r"batch.desc0: contains 1 non-finite value"):
        jaxglue.match_batch(params, batch._replace(desc0=desc))
    with pytest.raises(ValueError, match="batch.size1: image sizes"):
        jaxglue.match_batch(params, batch._replace(size1=np.zeros_like(batch.size1)))
    with pytest.raises(ValueError, match="batch.mask0: expected a bool mask"):
        jaxglue.match_batch(params, batch._replace(mask0=batch.mask0.astype(np.float32)))
    pred = np.asarray(batch.prior.pred_BA).copy()
    pred[0, 1, 0] = np.inf
    with pytest.raises(ValueError, match=r"batch.prior.pred_BA: contains 1 non-finite"):
        jaxglue.match_batch(params, batch._replace(prior=batch.prior._replace(pred_BA=pred)))
    big = batch._replace(desc0=batch.desc0 * np.float32(1e19), desc1=batch.desc1 * np.float32(1e19))
    with pytest.raises(ValueError, match="match_batch: the model's log assignment is not finite"):
        jaxglue.match_batch(raw_params, big)


# ----------------------------------------------------------------------------- fuzzing

FUZZ = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                derandomize=True)
magnitudes = st.sampled_from([1e-6, 1e-2, 1.0, 30.0, 1e3])


@st.composite
def pairs(draw):
    nA, nB = draw(st.integers(0, 60)), draw(st.integers(0, 60))
    H, W = draw(st.integers(8, 400)), draw(st.integers(8, 400))
    seed = draw(st.integers(0, 2 ** 31 - 1))
    rng = np.random.default_rng(seed)
    kA = rng.uniform(-0.5, [W - 0.5, H - 0.5], (nA, 2)).astype(np.float32)
    kB = rng.uniform(-0.5, [W - 0.5, H - 0.5], (nB, 2)).astype(np.float32)
    scale = draw(magnitudes)
    dA = (rng.normal(size=(nA, 16)) * scale).astype(np.float32)
    dB = (rng.normal(size=(nB, 16)) * scale).astype(np.float32)
    kind = draw(st.sampled_from(["none", "homography", "handmade"]))
    return kA, kB, dA, dB, (H, W), kind, rng


def _prior_for(kind, kA, kB, size, rng):
    if kind == "none":
        return None
    if kind == "homography":
        if len(kA) == 0 or len(kB) == 0:  # the builders refuse empty keypoint sets (a named error)
            return None
        Hm = np.eye(3) + rng.normal(size=(3, 3)) * np.array([[0.1, 0.1, 5], [0.1, 0.1, 5], [1e-4, 1e-4, 0.1]])
        if abs(np.linalg.det(Hm)) < 1e-6:
            Hm = np.eye(3)
        return priors.prior_from_homography(kA, kB, Hm * rng.choice([-1.0, 1.0]), size, size)
    # predictions anywhere from sub-pixel to 1e6 px away from the image: d2 over ~20 decades
    f = lambda n: (rng.normal(size=(n, 2)) * 10 ** rng.uniform(-3, 6)).astype(np.float32)
    sz = np.array(size, np.float32)
    return Prior(kA, kB, f(len(kA)), rng.uniform(size=len(kA)) < 0.7, f(len(kB)), rng.uniform(size=len(kB)) < 0.7,
                 sz, sz)


@FUZZ
@given(pairs())
def test_fuzz_match_gives_a_consistent_result_or_a_named_error(params, case):
    kA, kB, dA, dB, size, kind, rng = case
    pr = _prior_for(kind, kA, kB, size, rng)
    r = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=size, return_log_assignment=True)
    nA, nB = len(kA), len(kB)
    assert r.matches0.shape == (nA,) and r.matches1.shape == (nB,)
    assert r.log_assignment.shape == (nA + 1, nB + 1)
    assert not np.any(np.isnan(r.log_assignment))
    for i, j in enumerate(r.matches0):
        assert -1 <= j < nB
        if j >= 0:
            assert r.matches1[j] == i
    assert np.sum(r.matches0 >= 0) == np.sum(r.matches1 >= 0)
    assert np.all((r.matching_scores0 >= 0) & (r.matching_scores0 <= 1))
    # SuperGlue's scores: unmatched keypoints score at most the threshold (a mutual best below it) or 0
    assert np.all(r.matching_scores0[r.matches0 < 0] <= params.config.match_threshold)
    assert np.all(r.matching_scores0[r.matches0 >= 0] > params.config.match_threshold)


bad_values = st.sampled_from([np.nan, np.inf, -np.inf])


@FUZZ
@given(pairs(), st.sampled_from(["kpts", "desc", "scores", "prior"]), bad_values, st.integers(0, 10 ** 6))
def test_fuzz_one_bad_value_is_an_error_naming_its_argument(params, case, where, bad, pick):
    kA, kB, dA, dB, size, _, rng = case
    if len(kA) == 0:
        return
    kA, dA = kA.copy(), dA.copy()
    sA = np.ones(len(kA), np.float32)
    pr = _prior_for("handmade", kA, kB, size, rng) if where == "prior" else None
    if where == "kpts":
        kA[pick % len(kA), pick % 2] = bad
    elif where == "desc":
        dA[pick % len(dA), pick % 16] = bad
    elif where == "scores":
        sA[pick % len(sA)] = bad
    elif len(kB):
        pred = pr.pred_AB.copy()
        pred[pick % len(kA), pick % 2] = bad
        pr = pr._replace(pred_AB=pred)
    else:
        return
    name = {"kpts": r"kpts\[0\]", "desc": r"desc\[0\]", "scores": r"scores\[0\]", "prior": r"prior\.pred_AB"}[where]
    with pytest.raises(ValueError, match=name):
        jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=size,
                      scores=(sA, np.ones(len(kB), np.float32)))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(st.sampled_from([1, 9, 40]), st.sampled_from([1, 9, 40]), st.integers(0, 2 ** 31 - 1),
       st.sampled_from([1.0, -1.0]))
def test_fuzz_prior_builders_are_finite_nonnegative_and_sign_invariant(nA, nB, seed, sign):
    rng = np.random.default_rng(seed)
    size = (int(rng.integers(16, 300)), int(rng.integers(16, 300)))
    kA = rng.uniform(0, [size[1] - 1, size[0] - 1], (nA, 2)).astype(np.float32)
    kB = rng.uniform(0, [size[1] - 1, size[0] - 1], (nB, 2)).astype(np.float32)
    Hm = np.eye(3) + rng.normal(size=(3, 3)) * np.array([[0.2, 0.2, 20], [0.2, 0.2, 20], [1e-3, 1e-3, 0.2]])
    if abs(np.linalg.det(Hm)) < 1e-3:
        return
    a = priors.prior_from_homography(kA, kB, Hm, size, size)
    b = priors.prior_from_homography(kA, kB, sign * Hm, size, size)  # H and -H: one map
    for f in ("d2_AB", "d2_BA", "d2_AA", "d2_BB"):
        x = np.asarray(getattr(a, f))
        assert np.all(np.isfinite(x)) and np.all(x >= 0), f
        np.testing.assert_allclose(np.asarray(getattr(b, f)), x, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(a.valid_A), np.asarray(b.valid_A))
    depth = rng.uniform(0.0, 5.0, size).astype(np.float32) * (rng.uniform(size=size) > 0.2)
    K = np.array([[100.0, 0, size[1] / 2], [0, 100.0, size[0] / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = rng.normal(size=3) * 0.5
    c = priors.prior_from_depth(kA, kB, depth, depth, K, K, T)
    for f in ("d2_AB", "d2_BA"):
        x = np.asarray(getattr(c, f))
        assert np.all(np.isfinite(x)) and np.all(x >= 0), f
    with pytest.raises(ValueError, match="depth_A: a .* depth map for a"):
        priors.prior_from_depth(kA, kB, depth[:-1], depth, K, K, T, size, size)
