"""The matcher end to end: invariances, padding, buckets, batching, bad input, checkpoints."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxglue
from jaxglue import api, losses, model, sinkhorn
from jaxglue.prior import Prior, pad_prior, prior_from_homography, stack_priors

SIZE = (480, 640)
SMALL = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=64, layers=2, sinkhorn_iterations=50)


@pytest.fixture(scope="module")
def params():
    return jaxglue.init(SMALL, 0)


def make_pair(rng, nA=40, nB=35, C=32, shift=(6.0, -4.0)):
    """B sees a shifted copy of A's first keypoints (noisy descriptors) plus distractors."""
    kA = rng.uniform([20, 20], [620, 460], size=(nA, 2))
    n_common = min(nA, nB) - 5
    kB = np.concatenate([kA[:n_common] + shift, rng.uniform([20, 20], [620, 460], size=(nB - n_common, 2))])
    dA = rng.normal(size=(nA, C))
    dB = np.concatenate([dA[:n_common] + 0.2 * rng.normal(size=(n_common, C)), rng.normal(size=(nB - n_common, C))])
    H = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]])
    return kA, kB, dA, dB, prior_from_homography(kA, kB, H, SIZE, SIZE)


def permute_prior(pr: Prior, pA, pB) -> Prior:
    pr = pr.numpy()
    return pr._replace(kpts_A=pr.kpts_A[pA], kpts_B=pr.kpts_B[pB], pred_AB=pr.pred_AB[pA], valid_A=pr.valid_A[pA],
                       pred_BA=pr.pred_BA[pB], valid_B=pr.valid_B[pB])


def swap_prior(pr: Prior) -> Prior:
    return pr.swapped()


def test_config_validation():
    with pytest.raises(ValueError, match="MatcherConfig.attention"):
        jaxglue.MatcherConfig(attention="gauss")
    with pytest.raises(ValueError, match="MatcherConfig.heads"):
        jaxglue.MatcherConfig(heads=3)
    with pytest.raises(ValueError, match="MatcherConfig.sigma_init"):
        jaxglue.MatcherConfig(sigma_init=0.0)
    with pytest.raises(ValueError, match="unknown fields"):
        jaxglue.MatcherConfig.from_dict({"layers": 2, "depth": 3})
    cfg = jaxglue.MatcherConfig(layers=3)
    assert jaxglue.MatcherConfig.from_dict(__import__("json").loads(cfg.to_json())) == cfg


def test_init_is_compiled_once_per_config_with_the_eager_values():
    """init_variables compiles flax's init once per config; its weights equal the op-by-op
    init's to the bit (saved models and seeded runs keep their values), and another seed reuses the compiled init (no new compilation)."""
    cfg = model.MatcherConfig(descriptor_dim=8, model_dim=16, layers=1, sinkhorn_iterations=3,
                              assignment_prior=True, descriptor_skip=True)
    key = jax.random.PRNGKey(7)
    n = 4
    k, v, size = jnp.zeros((1, n, 2)), jnp.ones((1, n), bool), jnp.array([[480.0, 640.0]])
    dummy = model.PairBatch(k, k, jnp.zeros((1, n, 8)), jnp.zeros((1, n, 8)), jnp.ones((1, n)), jnp.ones((1, n)),
                            v, v, size, size, Prior(k, k, k, v, k, v, size, size))
    eager = model.Matcher(cfg).init(key, dummy)   # op by op
    got = model.init_variables(cfg, key)
    assert jax.tree.structure(got) == jax.tree.structure(eager)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(eager)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    before = model._init_compiled._cache_size()
    other = model.init_variables(cfg, jax.random.PRNGKey(8))
    assert model._init_compiled._cache_size() == before
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(other), jax.tree.leaves(got)))


def test_match_returns_typed_numpy_result(params, rng):
    kA, kB, dA, dB, pr = make_pair(rng)
    r = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    assert isinstance(r, jaxglue.MatchResult)
    assert r.matches0.shape == (40,) and r.matches1.shape == (35,) and r.matches0.dtype == np.int32
    assert r.log_assignment.shape == (41, 36) and isinstance(r.log_assignment, np.ndarray)
    # matches are mutual and scores are probabilities
    for i, j in enumerate(r.matches0):
        if j >= 0:
            assert r.matches1[j] == i
            assert np.isclose(r.matching_scores0[i], np.exp(r.log_assignment[i, j]), rtol=1e-5)
    assert np.all((r.matching_scores0 >= 0) & (r.matching_scores0 <= 1))
    # SuperGlue's scores: unmatched keypoints score at most the threshold (a mutual best below it) or 0
    assert np.all(r.matching_scores0[r.matches0 < 0] <= params.config.match_threshold)
    assert np.all(r.matching_scores0[r.matches0 >= 0] > params.config.match_threshold)


def test_permuting_keypoints_permutes_matches(params, rng):
    kA, kB, dA, dB, pr = make_pair(rng)
    r = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    pA, pB = rng.permutation(40), rng.permutation(35)
    rp = jaxglue.match(params, (kA[pA], kB[pB]), (dA[pA], dB[pB]), permute_prior(pr, pA, pB),
                       image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(rp.log_assignment[:-1, :-1], r.log_assignment[:-1, :-1][pA][:, pB], atol=1e-4)
    inv_B = np.argsort(pB)
    expected = np.where(r.matches0[pA] >= 0, inv_B[np.maximum(r.matches0[pA], 0)], -1)
    np.testing.assert_array_equal(rp.matches0, expected)


def test_swapping_images_swaps_outputs(params, rng):
    kA, kB, dA, dB, pr = make_pair(rng)
    r = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE)
    rs = jaxglue.match(params, (kB, kA), (dB, dA), swap_prior(pr), image_size=SIZE)
    # Sinkhorn updates rows before columns, so the outputs swap exactly only at convergence
    # (on this pair: max |diff| of the scores 0.13 at 50 iterations, 3.6e-4 at 1000); before
    # it, a few borderline matches may differ.
    assert np.mean(rs.matches0 == r.matches1) > 0.9 and np.mean(rs.matches1 == r.matches0) > 0.9
    p = jaxglue.init(dataclasses.replace(SMALL, sinkhorn_iterations=1000, sinkhorn_tolerance=0.0), 0)
    r = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    rs = jaxglue.match(p, (kB, kA), (dB, dA), swap_prior(pr), image_size=SIZE, return_log_assignment=True)
    np.testing.assert_array_equal(rs.matches0, r.matches1)
    np.testing.assert_array_equal(rs.matches1, r.matches0)
    np.testing.assert_allclose(rs.matching_scores0, r.matching_scores1, atol=2e-3)
    np.testing.assert_allclose(np.exp(rs.log_assignment), np.exp(r.log_assignment.T), atol=2e-3, rtol=1e-4)


def test_a_prior_without_predictions_is_prior_none(params, rng):
    """What prior-dropout training feeds (every row invalid) is what prior=None runs."""
    kA, kB, dA, dB, pr = make_pair(rng)
    empty = pr.without_predictions()
    assert not np.asarray(empty.valid_A).any() and not np.asarray(empty.valid_B).any()
    assert not np.asarray(empty.d2_AB).any()
    a = jaxglue.match(params, (kA, kB), (dA, dB), empty, image_size=SIZE, return_log_assignment=True)
    b = jaxglue.match(params, (kA, kB), (dA, dB), None, image_size=SIZE, return_log_assignment=True)
    c = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(a.log_assignment, b.log_assignment, atol=1e-5)
    assert np.abs(a.log_assignment - c.log_assignment).max() > 1e-2  # the prior did matter


def test_result_independent_of_padding(params, rng):
    kA, kB, dA, dB, pr = make_pair(rng)
    r = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    # the same pair padded by hand to much larger buckets, with junk in the padding
    NA, NB = 256, 128

    def pad(x, n, junk):
        return np.concatenate([x, junk(size=(n - len(x),) + x.shape[1:])])

    junk = lambda size: rng.uniform(0, 400, size)  # noqa: E731
    kA_p, kB_p = pad(np.asarray(pr.kpts_A, float), NA, junk), pad(np.asarray(pr.kpts_B, float), NB, junk)
    # junk predictions in the padding too (their rows are invalid)
    prp = jax.tree.map(lambda x: x[None], Prior(kA_p, kB_p, pad(np.asarray(pr.pred_AB, float), NA, junk),
                                                np.arange(NA) < 40, pad(np.asarray(pr.pred_BA, float), NB, junk),
                                                np.arange(NB) < 35, np.array(SIZE, float), np.array(SIZE, float)))
    batch = model.PairBatch(
        kA_p[None], kB_p[None],
        pad(dA, NA, rng.normal)[None], pad(dB, NB, rng.normal)[None],
        np.ones((1, NA)), np.ones((1, NB)), (np.arange(NA) < 40)[None], (np.arange(NB) < 35)[None],
        np.array([SIZE], float), np.array([SIZE], float), prp)
    batch = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if x.dtype.kind == "f" else jnp.asarray(x), batch)
    out = jaxglue.match_batch(params, batch, return_log_assignment=True)
    lp = np.asarray(out.log_assignment)[0]
    np.testing.assert_allclose(lp[:40, :35], r.log_assignment[:-1, :-1], atol=1e-4)
    np.testing.assert_allclose(lp[:40, -1], r.log_assignment[:-1, -1], atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out.matches0)[0, :40], r.matches0)
    assert np.all(np.asarray(out.matches0)[0, 40:] == -1)


def test_one_compilation_per_bucket(rng):
    p = jaxglue.init(dataclasses.replace(SMALL, sinkhorn_iterations=37), 1)  # a config no other test compiles
    before = api._match_padded._cache_size()
    for nA, nB in ((40, 35), (50, 60), (64, 33)):  # all in the (64, 64) bucket
        kA, kB, dA, dB, pr = make_pair(rng, nA, nB)
        jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE)
    assert api._match_padded._cache_size() == before + 1
    jaxglue.match(p, (kA, kB), (dA, dB), None, image_size=SIZE)  # no prior: same code path
    assert api._match_padded._cache_size() == before + 1
    kA, kB, dA, dB, pr = make_pair(rng, 100, 35)  # bucket (128, 64)
    jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE)
    assert api._match_padded._cache_size() == before + 2
    assert api.bucket_size(1) == 32 and api.bucket_size(512) == 512 and api.bucket_size(5000) == 5120


def test_pad_to_is_one_compiled_shape_for_every_count_with_the_same_matches(rng):
    """match(pad_to=N) (a SLAM front end's fixed shape): every count up to N reuses one
    compilation, and padding is masked, so the matches are those of the bucketed call."""
    p = jaxglue.init(dataclasses.replace(SMALL, sinkhorn_iterations=29), 3)  # a config no other test compiles
    pairs = [make_pair(rng, nA, nB) for nA, nB in ((40, 35), (20, 60), (64, 9))]  # buckets (64,64) (32,64) (64,32)
    before = api._match_padded._cache_size()
    fixed = [jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, pad_to=64) for kA, kB, dA, dB, pr in pairs]
    assert api._match_padded._cache_size() == before + 1
    for (kA, kB, dA, dB, pr), r in zip(pairs[:2], fixed):
        ref = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE)   # (64, 64), (32, 64): one more each
        np.testing.assert_array_equal(r.matches0, ref.matches0)
        np.testing.assert_array_equal(r.matches1, ref.matches1)
        np.testing.assert_allclose(r.matching_scores0, ref.matching_scores0, atol=1e-5)
    assert api._match_padded._cache_size() == before + 2      # (64, 64) was pad_to's shape already
    batched = jaxglue.match_batch(p, [dict(kpts=(kA, kB), desc=(dA, dB), prior=pr, image_size=SIZE)
                                      for kA, kB, dA, dB, pr in pairs], pad_to=64)
    for a, b in zip(batched, fixed):
        np.testing.assert_array_equal(a.matches0, b.matches0)
    with pytest.raises(ValueError, match="pad_to"):
        jaxglue.match_batch(p, [dict(kpts=pairs[0][:2], desc=pairs[0][2:4], image_size=SIZE)], pad_to=32)
    # the prior builders pad the same way (one compiled warp for every count)
    kA, kB = pairs[1][0], pairs[1][1]
    H = np.array([[1, 0, 6.0], [0, 1, -4.0], [0, 0, 1]])
    a, b = prior_from_homography(kA, kB, H, SIZE, SIZE), prior_from_homography(kA, kB, H, SIZE, SIZE, pad_to=64)
    for x, y in zip(a.numpy(), b.numpy()):
        if x is not None:
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
    kA, kB, dA, dB, pr = pairs[0]
    for bad in (39, 0, True, 64.0):
        with pytest.raises(ValueError, match="pad_to"):
            jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, pad_to=bad)
    with pytest.raises(ValueError, match="pad_to"):
        prior_from_homography(kA, kB, H, SIZE, SIZE, pad_to=16)


def test_threshold_is_a_call_argument_and_lightglue_layout(rng):
    p = jaxglue.init(dataclasses.replace(SMALL, sinkhorn_iterations=23), 2)  # a config no other test compiles
    kA, kB, dA, dB, pr = make_pair(rng)
    before = api._match_padded._cache_size()
    r0 = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=0.0)
    mutual = r0.matches0 >= 0
    assert mutual.sum() >= 5
    for t in (0.0, 0.01, float(np.median(r0.matching_scores0[mutual])), 0.999):
        r = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=t)
        # the same mutual matches, kept where the probability exceeds t
        np.testing.assert_array_equal(r.matches0, np.where(mutual & (r0.matching_scores0 > t), r0.matches0, -1))
        i = np.flatnonzero(r.matches0 >= 0)
        np.testing.assert_array_equal(r.matches, np.stack([i, r.matches0[i]], 1))
        np.testing.assert_array_equal(r.scores, r.matching_scores0[i])
        assert r.matches.dtype == np.int32 and r.matches.shape == (len(i), 2)
    assert api._match_padded._cache_size() == before + 1  # no recompilation per threshold
    # the config's threshold is the default
    default = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE)
    np.testing.assert_array_equal(default.matches0, jaxglue.match(
        p, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=p.config.match_threshold).matches0)
    for bad in (1.0, -0.1, "0.2", True):
        with pytest.raises(ValueError, match="threshold: expected a number in"):
            jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=bad)


def np_match_m2(pred, valid, kpts_other, size_other, metric, i, j):
    """Independent NumPy m2 = |M (x_j - p_i)|^2 / METRIC_SCALE in normalised units, 0 without a
    prediction (metric None: the identity)."""
    wh = np.array([size_other[1], size_other[0]], np.float64)
    d = (np.asarray(kpts_other, np.float64)[j] - np.asarray(pred, np.float64)[i]) / wh
    if metric is not None:
        d = np.einsum("kab,kb->ka", np.asarray(metric, np.float64)[i], d)
    from jaxglue.uncertainty import METRIC_SCALE
    return np.where(np.asarray(valid, bool)[i], np.sum(d * d, 1) / METRIC_SCALE, 0.0)


def test_prior_gate_drops_exactly_the_matches_the_prior_rules_out(params, rng):
    """With a covariance metric on both sides, a gate g keeps a match iff its squared
    Mahalanobis distance is <= g in both directions (NumPy reference); everything else about the
    result is unchanged, one compiled call serves every gate, and match_batch agrees."""
    from jaxglue.uncertainty import covariance_metric
    kA, kB, dA, dB, pr = make_pair(rng, nA=60, nB=55, shift=(3.0, -2.0))
    pr = pr.numpy()

    def metric(n):  # random SPD pixel covariances, 1-6 px standard deviations
        L = rng.uniform(1, 6, (n, 2, 1)) * np.eye(2) + np.tril(rng.normal(0, 1.5, (n, 2, 2)), -1)
        return np.asarray(covariance_metric(jnp.asarray(L @ np.swapaxes(L, 1, 2), jnp.float32), SIZE))

    pr = pr._replace(metric_AB=metric(len(kA)), metric_BA=metric(len(kB)),
                     pred_AB=pr.pred_AB + rng.normal(0, 4, pr.pred_AB.shape).astype(np.float32),
                     valid_B=pr.valid_B & (rng.uniform(size=len(kB)) > 0.3))  # some rows without a prediction
    before = api._match_padded._cache_size()
    r0 = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=0.0)
    i = np.flatnonzero(r0.matches0 >= 0)
    j = r0.matches0[i]
    assert len(i) >= 20
    m_ab = np_match_m2(pr.pred_AB, pr.valid_A, kB, SIZE, pr.metric_AB, i, j)
    m_ba = np_match_m2(pr.pred_BA, pr.valid_B, kA, SIZE, pr.metric_BA, j, i)
    worst = np.maximum(m_ab, m_ba)
    for g in (float(np.quantile(worst, 0.3)), float(np.median(worst)), 9.21):
        r = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=0.0, prior_gate=g)
        keep = worst <= g
        assert 0 < keep.sum() < len(i) or g == 9.21
        want0 = np.full(len(kA), -1, np.int32)
        want0[i[keep]] = j[keep]
        np.testing.assert_array_equal(r.matches0, want0)
        want1 = np.full(len(kB), -1, np.int32)
        want1[j[keep]] = i[keep]
        np.testing.assert_array_equal(r.matches1, want1)
        # the probabilities are the model's, gated or not
        np.testing.assert_array_equal(r.matching_scores0, r0.matching_scores0)
        [rb] = jaxglue.match_batch(params, [dict(kpts=(kA, kB), desc=(dA, dB), prior=pr, image_size=SIZE)],
                                   threshold=0.0, prior_gate=g)
        np.testing.assert_array_equal(rb.matches0, r.matches0)
    assert api._match_padded._cache_size() == before + 1  # one shape (a batch of one is match's): not one per gate
    # 0 is off; without a prior there is nothing to gate
    np.testing.assert_array_equal(jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=0.0,
                                                prior_gate=0.0).matches0, r0.matches0)
    free = jaxglue.match(params, (kA, kB), (dA, dB), None, image_size=SIZE, threshold=0.0)
    np.testing.assert_array_equal(jaxglue.match(params, (kA, kB), (dA, dB), None, image_size=SIZE, threshold=0.0,
                                                prior_gate=1e-6).matches0, free.matches0)
    # the config's gate is the default
    gated = jaxglue.MatcherParams(params.variables, dataclasses.replace(params.config, prior_gate=float(np.median(worst))))
    np.testing.assert_array_equal(
        jaxglue.match(gated, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=0.0).matches0,
        jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=0.0,
                      prior_gate=float(np.median(worst))).matches0)
    for bad in (-1.0, float("nan"), float("inf"), "9", True):
        with pytest.raises(ValueError, match="prior_gate: expected a finite number >= 0"):
            jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, prior_gate=bad)
    with pytest.raises(ValueError, match="MatcherConfig.prior_gate"):
        dataclasses.replace(params.config, prior_gate=-2.0)
    # a checkpoint saved before the field existed has no gate
    d = json.loads(params.config.to_json())
    del d["prior_gate"]
    assert jaxglue.MatcherConfig.from_dict(d).prior_gate == 0.0


def test_batched_equals_single(params, rng):
    # 6 pairs: more than api.BATCH_CHUNK, so the forward runs in lax.map chunks of gcd(6, 4) = 2
    B = 6
    assert B > api.BATCH_CHUNK and B % api.BATCH_CHUNK
    pairs = [make_pair(rng, 30 + i, 28 + 2 * i) for i in range(B)]
    singles = [jaxglue.match(params, (a, b), (c, d), pr, image_size=SIZE, return_log_assignment=True)
               for a, b, c, d, pr in pairs]
    N, M = 64, 64

    def padded(x, n):
        return np.pad(x, [(0, n - len(x))] + [(0, 0)] * (x.ndim - 1))

    def stack(f):
        return np.stack([f(p) for p in pairs])

    prior = stack_priors([pad_prior(p[4], N, M) for p in pairs])
    batch = model.PairBatch(stack(lambda p: padded(p[0], N)), stack(lambda p: padded(p[1], M)),
                            stack(lambda p: padded(p[2], N)), stack(lambda p: padded(p[3], M)),
                            np.ones((B, N)), np.ones((B, M)),
                            stack(lambda p: np.arange(N) < len(p[0])), stack(lambda p: np.arange(M) < len(p[1])),
                            np.array([SIZE] * B, float), np.array([SIZE] * B, float), prior)
    batch = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if x.dtype.kind == "f" else jnp.asarray(x), batch)
    out = jaxglue.match_batch(params, batch, return_log_assignment=True)
    # a batch whose priors belong to other pairs' keypoints is refused, naming the pair
    swapped = stack_priors([pad_prior(pairs[(i + 1) % B][4], N, M) for i in range(B)])
    with pytest.raises(ValueError, match="batch.prior: pair 0 was built for other keypoints than batch.kpts0"):
        jaxglue.match_batch(params, batch._replace(prior=swapped))
    for b, (s, p) in enumerate(zip(singles, pairs)):
        n, m = len(p[0]), len(p[1])
        np.testing.assert_array_equal(np.asarray(out.matches0)[b, :n], s.matches0)
        np.testing.assert_allclose(np.asarray(out.log_assignment)[b, :n, :m], s.log_assignment[:-1, :-1], atol=1e-4)
    # the list form: match's arguments per pair, match's NumPy results (one with no keypoints)
    listed = [dict(kpts=(a, b), desc=(c, d), prior=pr, image_size=SIZE) for a, b, c, d, pr in pairs]
    listed.append(dict(kpts=(pairs[0][0][:0], pairs[0][1]), desc=(pairs[0][2][:0], pairs[0][3]), image_size=SIZE))
    got = jaxglue.match_batch(params, listed, return_log_assignment=True)
    assert len(got) == B + 1 and got[-1].matches0.shape == (0,) and np.all(got[-1].matches1 == -1)
    for r, s in zip(got, singles):
        assert isinstance(r.matches0, np.ndarray)
        np.testing.assert_array_equal(r.matches0, s.matches0)
        np.testing.assert_array_equal(r.matches, s.matches)
        np.testing.assert_allclose(r.log_assignment, s.log_assignment, atol=1e-4)
    # an epipolar prior (line metrics) in the same call as point priors
    a, b_, c, d, _ = pairs[0]
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 0.1  # a sideways baseline: horizontal epipolar lines
    epi = jaxglue.prior_from_epipolar(a, b_, K, K, T, SIZE, SIZE)
    mixed = jaxglue.match_batch(params, [dict(kpts=(a, b_), desc=(c, d), prior=epi, image_size=SIZE), listed[1]])
    np.testing.assert_array_equal(mixed[0].matches0, jaxglue.match(params, (a, b_), (c, d), epi, image_size=SIZE).matches0)
    np.testing.assert_array_equal(mixed[1].matches0, singles[1].matches0)
    with pytest.raises(ValueError, match=r"batch\[1\]: desc\[0\]"):
        jaxglue.match_batch(params, [listed[0], dict(listed[1], desc=(pairs[1][2][:-1], pairs[1][3]))])
    with pytest.raises(ValueError, match=r"batch\[0\]: expected a dict with kpts"):
        jaxglue.match_batch(params, [dict(listed[0], kpts0=1)])


def test_large_attention_in_row_chunks_gives_the_same_assignment(params, rng, monkeypatch):
    """At N x M >= attention.CHUNK_MIN_ELEMENTS the model computes attention in row chunks,
    each chunk's prior distances from its own rows; here the limits are lowered so that a small
    pair takes that path (another compute-dtype spelling of the same model retraces it)."""
    from jaxglue import attention
    kA, kB, dA, dB, hom = make_pair(rng, 60, 50)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 0.1
    epi = jaxglue.prior_from_epipolar(kA, kB, K, K, T, SIZE, SIZE)   # per-row metrics
    assert epi.metric_AB is not None
    refs = {name: jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
            for name, pr in (("homography", hom), ("epipolar", epi))}
    batch, _ = api.pad_pair(params, (kA, kB), (dA, dB), hom, image_size=SIZE)

    def loops(p):
        return str(jax.make_jaxpr(lambda b: model.forward(p, b))(batch)).count("scan[")

    one_piece = loops(params)
    monkeypatch.setattr(attention, "CHUNK_ROWS", 16)
    monkeypatch.setattr(attention, "CHUNK_MIN_ELEMENTS", 1)
    chunked = params.with_compute_dtype("float32")   # "auto" is float32 in the tests: same products
    assert chunked.config != params.config
    assert loops(chunked) == one_piece + 8   # one chunk loop per attention: 2 layers x 2 steps x 2 images
    for name, pr in (("homography", hom), ("epipolar", epi)):   # no prior: test_sinkhorn_attention
        got = jaxglue.match(chunked, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
        np.testing.assert_array_equal(got.matches0, refs[name].matches0, err_msg=name)
        np.testing.assert_allclose(got.log_assignment, refs[name].log_assignment, atol=1e-4, err_msg=name)


def test_empty_keypoint_sets(params, rng):
    kA, kB, dA, dB, _ = make_pair(rng)
    for a, b, c, d in ((kA[:0], kB, dA[:0], dB), (kA, kB[:0], dA, dB[:0]), (kA[:0], kB[:0], dA[:0], dB[:0])):
        r = jaxglue.match(params, (a, b), (c, d), None, image_size=SIZE, return_log_assignment=True)
        assert np.all(r.matches0 == -1) and np.all(r.matches1 == -1)
        assert r.matches0.shape == (len(a),) and r.log_assignment.shape == (len(a) + 1, len(b) + 1)


def test_bad_input(params, rng):
    kA, kB, dA, dB, pr = make_pair(rng)
    m = lambda *a, **k: jaxglue.match(params, *a, **k)  # noqa: E731
    with pytest.raises(ValueError, match=r"desc\[0\]: expected shape"):
        m((kA, kB), (dA[:-1], dB), pr, image_size=SIZE)
    with pytest.raises(ValueError, match=r"desc\[1\]: descriptors have 16 dims but the model expects descriptor_dim=32"):
        m((kA, kB), (dA, dB[:, :16]), pr, image_size=SIZE)
    bad = dA.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match=r"desc\[0\]: contains 1 non-finite"):
        m((kA, kB), (bad, dB), pr, image_size=SIZE)
    with pytest.raises(ValueError, match="image_size: required"):
        m((kA, kB), (dA, dB), pr)
    with pytest.raises(ValueError, match=r"kpts\[1\]: keypoint .* lies far outside"):
        m((kA, kB[:, ::-1] * 2), (dA, dB), pr, image_size=SIZE)
    with pytest.raises(ValueError, match="prior.kpts_B: expected shape"):
        m((kA, kB[:-1]), (dA, dB[:-1]), pr, image_size=SIZE)
    # the right shapes but built for other keypoints (reordered) or another image size
    with pytest.raises(ValueError, match=r"prior: built for other keypoints than kpts\[1\] \(keypoint 0 is"):
        m((kA, kB[::-1]), (dA, dB[::-1]), pr, image_size=SIZE)
    with pytest.raises(ValueError, match=r"prior: built for image size \(H, W\) = \(480.0, 640.0\) of A"):
        m((kA, kB), (dA, dB), pr, image_size=(960, 1280))
    with pytest.raises(ValueError, match="kpts: expected a pair"):
        m(kA, (dA, dB), pr, image_size=SIZE)
    with pytest.raises(ValueError, match="params: expected MatcherParams"):
        jaxglue.match({"params": {}}, (kA, kB), (dA, dB), pr, image_size=SIZE)
    plain = jaxglue.init(jaxglue.MatcherConfig(descriptor_dim=32, model_dim=64, attention="none"), 0)
    with pytest.raises(ValueError, match="prior: this model was built with attention='none'"):
        jaxglue.match(plain, (kA, kB), (dA, dB), pr, image_size=SIZE)
    # slightly outside the image (undistortion) is accepted
    shifted = kA - [25.0, 0.0]
    jaxglue.match(params, (shifted, kB), (dA, dB), prior_from_homography(shifted, kB, np.eye(3), SIZE, SIZE),
                  image_size=SIZE)


# one case in the default suite; the other attention modes compile a model each (~10-15 s)
@pytest.mark.parametrize("mode,heads", [pytest.param("none", 4, marks=pytest.mark.slow),
                                        pytest.param("direct", 1, marks=pytest.mark.slow),
                                        ("probabilistic", 1),
                                        pytest.param("probabilistic", 2, marks=pytest.mark.slow)])
def test_gradients_finite_and_sigma_trains(mode, heads, rng):
    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, heads=heads,
                                attention=mode, sinkhorn_iterations=20)
    p = jaxglue.init(cfg, 0)
    kA, kB, dA, dB, pr = make_pair(rng, 20, 20)
    f32 = lambda x: jnp.asarray(x, jnp.float32)[None]  # noqa: E731
    batch = model.PairBatch(f32(kA), f32(kB), f32(dA), f32(dB), jnp.ones((1, 20)), jnp.ones((1, 20)),
                            jnp.ones((1, 20), bool), jnp.ones((1, 20), bool), f32(SIZE), f32(SIZE),
                            jax.tree.map(lambda x: jnp.asarray(x)[None], pr))
    gt = jnp.asarray(np.r_[np.arange(15), [-1] * 5], jnp.int32)[None]

    def loss_fn(variables):
        lp = model.forward(jaxglue.MatcherParams(variables, cfg), batch)
        return losses.matching_loss(lp, gt, gt, batch.mask0, batch.mask1).mean()

    g = jax.jit(jax.grad(loss_fn))(p.variables)  # jit: one compile instead of op-by-op dispatch
    leaves = jax.tree.leaves(g)
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
    if mode == "probabilistic":
        assert np.abs(np.asarray(g["params"]["log_sigma"])).max() > 0
        assert model.sigmas(p).shape == (1, 2)
        np.testing.assert_allclose(model.sigmas(p), cfg.sigma_init, rtol=1e-6)


def test_capture_attention(params, rng):
    kA, kB, dA, dB, pr = make_pair(rng, 20, 20)
    f32 = lambda x: jnp.asarray(x, jnp.float32)[None]  # noqa: E731
    batch = model.PairBatch(f32(kA), f32(kB), f32(dA), f32(dB), jnp.ones((1, 20)), jnp.ones((1, 20)),
                            jnp.ones((1, 20), bool), jnp.ones((1, 20), bool), f32(SIZE), f32(SIZE),
                            jax.tree.map(lambda x: jnp.asarray(x)[None], pr))
    _, inter = jax.jit(model.forward, static_argnames="capture_attention")(params, batch, capture_attention=True)
    a = inter["layers_1"]["attention0"][0]  # cross step of layer 1: A's queries over B
    assert a.shape == (1, 1, 20, 20)
    np.testing.assert_allclose(np.asarray(a).sum(-1), 1.0, atol=1e-5)


def test_save_load_roundtrip(params, rng, tmp_path):
    kA, kB, dA, dB, pr = make_pair(rng)
    path = jaxglue.save(params, tmp_path / "model", extra={"note": "test"})
    loaded = jaxglue.load(path)
    assert loaded.config == params.config
    a = jaxglue.match(params, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    b = jaxglue.match(loaded, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    np.testing.assert_array_equal(a.log_assignment, b.log_assignment)
    # overwriting is atomic and leaves no temporary folders behind
    jaxglue.save(jaxglue.init(SMALL, 7), path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]
    assert not np.array_equal(jaxglue.load(path).variables["params"]["bin_score"] * 0 + 1, 0)


def test_load_bad_paths(tmp_path):
    with pytest.raises(ValueError, match="no checkpoint folder"):
        jaxglue.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="is not a jaxglue checkpoint"):
        jaxglue.load(tmp_path / "empty")
    p = jaxglue.save(jaxglue.init(SMALL, 0), tmp_path / "m")
    meta = (p / "jaxglue.json").read_text().replace('"format": 1', '"format": 99')
    (p / "jaxglue.json").write_text(meta)
    with pytest.raises(ValueError, match="checkpoint format 99"):
        jaxglue.load(p)
    # config says 3 layers, weights have 2
    p2 = jaxglue.save(jaxglue.init(SMALL, 0), tmp_path / "m2")
    (p2 / "jaxglue.json").write_text((p2 / "jaxglue.json").read_text().replace('"layers": 2', '"layers": 3'))
    with pytest.raises(ValueError, match="do not match the saved config"):
        jaxglue.load(p2)


def test_damaged_weight_files_are_named_as_damage_not_as_a_config_mismatch(tmp_path):
    """Weight files deleted or cut short: the error says the checkpoint is damaged and what is
    missing, not that the weights mismatch the config (which they would not, if intact)."""
    import shutil

    base = jaxglue.save(jaxglue.init(SMALL, 0), tmp_path / "base")

    def damaged(name, damage):
        d = tmp_path / name
        shutil.copytree(base, d)
        damage(d / "variables")
        return d

    def biggest(v):
        return max((f for f in v.rglob("*") if f.is_file() and f.parent.name == "d"), key=lambda f: f.stat().st_size)

    def truncate(v):
        f = biggest(v)
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])

    cases = {"no_weights": (lambda v: shutil.rmtree(v), r"damaged: its weights folder .*variables is missing"),
             "no_index": (lambda v: (v / "_METADATA").unlink(), r"damaged: the index of its weights"),
             "no_manifest": (lambda v: (v / "manifest.ocdbt").unlink(), r"damaged: the index of its weights"),
             "no_arrays": (lambda v: shutil.rmtree(biggest(v).parent),
                           r"damaged: an array file .* is missing, truncated or corrupt"),
             "truncated": (truncate, r"damaged: an array file .* is missing, truncated or corrupt")}
    for name, (damage, message) in cases.items():
        with pytest.raises(ValueError, match=message) as e:
            jaxglue.load(damaged(name, damage))
        assert "do not match the saved config" not in str(e.value), name


def test_fast_sinkhorn_agrees_with_log_domain_model(rng):
    """The default (scaling-domain) Sinkhorn and the log-domain reference give the same model output."""
    kA, kB, dA, dB, pr = make_pair(rng, 300, 280)
    out = {}
    for mode in ("scaling", "log"):
        # the same 100 iterations in both (match would stop the scaling one at its tolerance)
        cfg = jaxglue.MatcherConfig(descriptor_dim=32, sinkhorn_mode=mode, sinkhorn_tolerance=0.0)
        p = jaxglue.init(cfg, 0)
        out[mode] = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    a, b = out["scaling"].log_assignment, out["log"].log_assignment
    # where probabilities matter (P > 1e-6); below that float32 rounding of tiny values differs.
    # Measured: 4.8e-5 on keypoint entries, 1.1e-4 on the dustbin row/column (which sum
    # hundreds of entries); max |P_a - P_b| 1.8e-6.
    real = b[:-1, :-1] > np.log(1e-6)
    assert np.abs(a - b)[:-1, :-1][real].max() < 1e-4
    assert max(np.abs(a - b)[-1].max(), np.abs(a - b)[:, -1].max()) < 3e-4
    pa, pb = np.exp(a), np.exp(b)
    # the dustbin-dustbin corner holds the unmatched mass (hundreds): compared relatively
    assert abs(pa[-1, -1] - pb[-1, -1]) < 1e-5 * pb[-1, -1]
    pa[-1, -1] = pb[-1, -1] = 0.0
    assert np.abs(pa - pb).max() < 1e-5
    np.testing.assert_array_equal(out["scaling"].matches0, out["log"].matches0)


def test_raw_and_unit_descriptors_give_the_same_matches(shared_data):
    """cv2.SIFT returns descriptors of norm ~512; the shipped model (descriptor_norm "l2")
    normalises them as in training, so raw and L2-normalised inputs give the same matches."""
    import cv2

    from jaxglue.data.tum_format import read_tum

    seq = read_tum(shared_data / "tum_fr1_rpy")[0]
    sift = cv2.SIFT_create(512)
    kd = [sift.detectAndCompute(seq.image(i), None) for i in (0, 4)]
    kpts = [np.float32([k.pt for k in kps]) for kps, _ in kd]
    raw = [d.astype(np.float32) for _, d in kd]
    assert 300 < np.median(np.linalg.norm(raw[0], axis=1)) < 700
    unit = [d / np.linalg.norm(d, axis=1, keepdims=True) for d in raw]
    p = jaxglue.load("pretrained")
    assert p.config.descriptor_norm == "l2"
    a = jaxglue.match(p, kpts, raw, image_size=seq.image_size)
    b = jaxglue.match(p, kpts, unit, image_size=seq.image_size)
    assert (a.matches0 >= 0).sum() > 50
    np.testing.assert_array_equal(a.matches0, b.matches0)
    np.testing.assert_allclose(a.matching_scores0, b.matching_scores0, atol=1e-4)
    # "none" uses descriptors as given: raw ones then change the answer
    q = model.MatcherParams(p.variables, dataclasses.replace(p.config, descriptor_norm="none"))
    c = jaxglue.match(q, kpts, raw, image_size=seq.image_size)
    assert not np.array_equal(a.matches0, c.matches0)
    with pytest.raises(ValueError, match="descriptor_norm"):
        jaxglue.MatcherConfig(descriptor_norm="unit")


def np_mutual_matches(log_P, mask0, mask1, threshold):
    """extract_matches written out in NumPy for one pair: mutual first-argmax, then threshold."""
    P = log_P[:-1, :-1]
    idx0, idx1 = P.argmax(1), P.argmax(0)
    m0 = np.full(P.shape[0], -1)
    s0 = np.zeros(P.shape[0])
    for i, j in enumerate(idx0):
        if mask0[i] and idx1[j] == i and P[i, j] > -1e8:
            s0[i] = np.exp(P[i, j])
            if s0[i] > threshold:
                m0[i] = j
    m1 = np.full(P.shape[1], -1)
    for i, j in enumerate(m0):
        if j >= 0 and mask1[j]:
            m1[j] = i
    return m0, m1, s0


def test_extract_matches_agrees_with_numpy_including_ties_and_padding(rng):
    """The two-reduction argmax picks the first maximum as np.argmax does: rounded scores make
    ties in rows and columns; padded columns (NEG) never win; padded rows never match."""
    from jaxglue.sinkhorn import NEG

    for rounding in (False, True):
        log_P = rng.normal(size=(2, 61, 45)).astype(np.float32) - 3
        if rounding:
            log_P = np.round(log_P * 2) / 2
        mask0 = np.arange(60)[None] < np.array([[60], [51]])
        mask1 = np.arange(44)[None] < np.array([[44], [30]])
        for b in range(2):
            log_P[b, :-1][~mask0[b]] = NEG
            log_P[b, :, :-1][:, ~mask1[b]] = NEG
        m0, m1, s0, _ = jax.jit(model.extract_matches)(log_P, mask0, mask1, 0.01)
        for b in range(2):
            r0, r1, rs0 = np_mutual_matches(log_P[b], mask0[b], mask1[b], 0.01)
            np.testing.assert_array_equal(np.asarray(m0[b]), r0)
            np.testing.assert_array_equal(np.asarray(m1[b]), r1)
            np.testing.assert_allclose(np.asarray(s0[b]), rs0, rtol=1e-6)
    x = jnp.asarray(np.round(rng.normal(size=(3, 50, 70))))
    for axis in (1, 2):
        np.testing.assert_array_equal(model.first_argmax(x, axis), jnp.argmax(x, axis))


def test_early_stopped_sinkhorn_changes_the_assignment_by_its_tolerance(rng):
    """match stops Sinkhorn at config.sinkhorn_tolerance; against the fixed 100 iterations its
    probabilities move by about that much and the matches stay."""
    kA, kB, dA, dB, pr = make_pair(rng, 300, 280)
    cfg = jaxglue.MatcherConfig(descriptor_dim=32)
    assert cfg.sinkhorn_tolerance == 3e-2
    out = {}
    for tol in (0.0, 1e-3, 3e-2):
        p = jaxglue.init(dataclasses.replace(cfg, sinkhorn_tolerance=tol), 0)
        out[tol] = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    for tol in (1e-3, 3e-2):
        pa, pb = np.exp(out[0.0].log_assignment[:-1]), np.exp(out[tol].log_assignment[:-1])
        assert np.abs(pa - pb).max() < 2 * tol
        np.testing.assert_array_equal(out[0.0].matches0, out[tol].matches0)
    with pytest.raises(ValueError, match="sinkhorn_tolerance"):
        jaxglue.MatcherConfig(sinkhorn_tolerance=-1e-3)


def test_assignment_prior_is_wired_equivariant_and_trains(rng):
    """A model whose prior also enters the assignment scores: a strong weight makes a clean
    prior decide the matches, keypoint permutations permute them, a prior without predictions
    is prior=None, and the weight and dof get gradients."""
    cfg = dataclasses.replace(SMALL, assignment_prior=True, assignment_prior_weight_init=10.0,
                              match_threshold=0.05)
    p = jaxglue.init(cfg, 0)
    kA, kB, dA, dB, pr = make_pair(rng)
    dB = rng.normal(size=dB.shape)  # descriptors say nothing: only the prior can match
    r = jaxglue.match(p, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    common = np.arange(30)
    assert np.mean(r.matches0[common] == common) > 0.9
    assert np.all(r.matches0[30:] == -1) or np.mean(r.matches0[30:] == -1) > 0.6
    weak = jaxglue.init(dataclasses.replace(SMALL, match_threshold=0.05), 0)
    assert np.mean(jaxglue.match(weak, (kA, kB), (dA, dB), pr, image_size=SIZE).matches0[common] == common) < 0.6

    pA, pB = rng.permutation(40), rng.permutation(35)
    rp = jaxglue.match(p, (kA[pA], kB[pB]), (dA[pA], dB[pB]), permute_prior(pr, pA, pB),
                       image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(rp.log_assignment[:-1, :-1], r.log_assignment[:-1, :-1][pA][:, pB], atol=1e-4)

    a = jaxglue.match(p, (kA, kB), (dA, dB), pr.without_predictions(), image_size=SIZE, return_log_assignment=True)
    b = jaxglue.match(p, (kA, kB), (dA, dB), None, image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(a.log_assignment, b.log_assignment, atol=1e-5)

    f32 = lambda x: jnp.asarray(x, jnp.float32)[None]  # noqa: E731
    batch = model.PairBatch(f32(kA), f32(kB), f32(dA), f32(dB), jnp.ones((1, 40)), jnp.ones((1, 35)),
                            jnp.ones((1, 40), bool), jnp.ones((1, 35), bool), f32(SIZE), f32(SIZE),
                            jax.tree.map(lambda x: jnp.asarray(x)[None], pr))
    gt0 = jnp.asarray(np.r_[np.arange(30), [-1] * 10], jnp.int32)[None]
    gt1 = jnp.asarray(np.r_[np.arange(30), [-1] * 5], jnp.int32)[None]
    g = jax.jit(jax.grad(lambda v: losses.matching_loss(model.forward(jaxglue.MatcherParams(v, cfg), batch),
                                                        gt0, gt1, batch.mask0, batch.mask1).mean()))(p.variables)
    ga = np.asarray(g["params"]["log_assignment_prior"])
    assert ga.shape == (2,) and np.all(np.isfinite(ga)) and np.abs(ga).max() > 0
    with pytest.raises(ValueError, match="MatcherConfig.assignment_prior"):
        jaxglue.MatcherConfig(attention="none", heads=4, assignment_prior=True)


def test_descriptor_skip_adds_the_scaled_cosine_to_the_scores(rng):
    """With the GNN's own scores zeroed (final projection = 0), a descriptor-skip model's log P
    is the log-space Sinkhorn of a * (cos - 1) computed in NumPy; raw and unit descriptors give
    the same assignment; keypoint permutations permute it; the scale gets a gradient."""
    from flax import traverse_util

    cfg = dataclasses.replace(SMALL, descriptor_skip=True, descriptor_skip_init=25.0)
    p = jaxglue.init(cfg, 0)
    flat = traverse_util.flatten_dict(p.variables, sep="/")
    assert flat["params/log_descriptor_skip"].shape == ()
    flat = {k: (jnp.zeros_like(v) if k.startswith("params/final_proj/") else v) for k, v in flat.items()}
    zeroed = jaxglue.MatcherParams(traverse_util.unflatten_dict(flat, sep="/"), cfg)
    kA, kB, dA, dB, pr = make_pair(rng)
    uA = dA / np.linalg.norm(dA, axis=1, keepdims=True)
    uB = dB / np.linalg.norm(dB, axis=1, keepdims=True)
    want = sinkhorn.log_optimal_transport(jnp.asarray(25.0 * (uA @ uB.T - 1.0), jnp.float32)[None],
                                          jnp.float32(cfg.bin_score_init), cfg.sinkhorn_iterations)
    f32 = lambda x: jnp.asarray(x, jnp.float32)[None]  # noqa: E731
    batch = model.PairBatch(f32(kA), f32(kB), f32(dA), f32(dB), jnp.ones((1, 40)), jnp.ones((1, 35)),
                            jnp.ones((1, 40), bool), jnp.ones((1, 35), bool), f32(SIZE), f32(SIZE),
                            jax.tree.map(lambda x: jnp.asarray(x)[None], pr))
    got = jax.jit(model.forward)(zeroed, batch)   # the fixed iteration count, as in training
    np.testing.assert_allclose(np.asarray(got)[0, :-1, :-1], np.asarray(want)[0, :-1, :-1], atol=1e-3)
    r = jaxglue.match(zeroed, (kA, kB), (dA, dB), pr, image_size=SIZE, threshold=0.0)
    assert np.mean(r.matches0[:30] == np.arange(30)) > 0.9   # the cosine alone ranks the common points first

    trained = jaxglue.init(cfg, 1)
    a = jaxglue.match(trained, (kA, kB), (dA, dB), pr, image_size=SIZE, return_log_assignment=True)
    b = jaxglue.match(trained, (kA, kB), (512 * uA, 512 * uB), pr, image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(a.log_assignment, b.log_assignment, atol=1e-4)
    pA, pB = rng.permutation(40), rng.permutation(35)
    rp = jaxglue.match(trained, (kA[pA], kB[pB]), (dA[pA], dB[pB]), permute_prior(pr, pA, pB),
                       image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(rp.log_assignment[:-1, :-1], a.log_assignment[:-1, :-1][pA][:, pB], atol=1e-4)

    batch = batch._replace(prior=None)   # and without a prior
    gt0 = jnp.asarray(np.r_[np.arange(30), [-1] * 10], jnp.int32)[None]
    gt1 = jnp.asarray(np.r_[np.arange(30), [-1] * 5], jnp.int32)[None]
    g = jax.jit(jax.grad(lambda v: losses.matching_loss(model.forward(jaxglue.MatcherParams(v, cfg), batch),
                                                        gt0, gt1, batch.mask0, batch.mask1).mean()))(trained.variables)
    gs = np.asarray(g["params"]["log_descriptor_skip"])
    assert np.isfinite(gs) and abs(gs) > 0
    with pytest.raises(ValueError, match="MatcherConfig.descriptor_skip_init"):
        jaxglue.MatcherConfig(descriptor_skip=True, descriptor_skip_init=0.0)


@pytest.mark.slow  # ~30 s (four bucket-pair compiles); test_one_compilation_per_bucket stays in the default suite
def test_warmup_compiles_every_bucket_pair_so_later_calls_do_not():
    from jaxglue.api import _match_padded
    from jaxglue.prior import prior_from_depth
    from jaxglue.uncertainty import pose_covariance

    params = jaxglue.init(jaxglue.MatcherConfig(descriptor_dim=16, model_dim=32, layers=1, sinkhorn_iterations=5))
    times = jaxglue.warmup(params, counts=(20, 50), image_size=(60, 80), prior="covariance")
    assert set(times) == {(32, 32), (32, 64), (64, 32), (64, 64)} and all(t > 0 for t in times.values())
    compiled = _match_padded._cache_size()
    rng = np.random.default_rng(1)
    K = np.array([[80.0, 0, 39.5], [0, 80.0, 29.5], [0, 0, 1]], np.float32)
    for nA, nB in ((17, 45), (60, 3), (33, 64)):
        kA = rng.uniform([0, 0], [79, 59], (nA, 2)).astype(np.float32)
        kB = rng.uniform([0, 0], [79, 59], (nB, 2)).astype(np.float32)
        T = np.eye(4, dtype=np.float32)
        T[0, 3] = 0.05
        pr = prior_from_depth(kA, kB, np.full((60, 80), 1.5, np.float32), np.full((60, 80), 1.5, np.float32), K, K, T,
                              pose_cov=pose_covariance(0.5, 0.02))
        jaxglue.match(params, (kA, kB), (rng.normal(size=(nA, 16)), rng.normal(size=(nB, 16))), pr, image_size=(60, 80))
    assert _match_padded._cache_size() == compiled
    # the measure sees a compile: a call the warm-up did not cover (bucket 128, no prior) adds one
    k = rng.uniform([0, 0], [79, 59], (100, 2)).astype(np.float32)
    jaxglue.match(params, (k, k), (rng.normal(size=(100, 16)),) * 2, image_size=(60, 80))
    assert _match_padded._cache_size() == compiled + 1
    with pytest.raises(ValueError, match="prior"):
        jaxglue.warmup(params, prior="homography")
    with pytest.raises(ValueError, match="counts"):
        jaxglue.warmup(params, counts=())
