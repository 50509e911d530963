"""Sinkhorn and attention against NumPy references; masking and padding properties."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxglue import attention as A
from jaxglue.sinkhorn import NEG, log_optimal_transport


def np_logsumexp(x, axis):
    m = np.max(x, axis=axis, keepdims=True)
    return (m + np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True))).squeeze(axis)


def np_sinkhorn(scores, alpha, iters):
    """SuperGlue's log_optimal_transport, written from its published math in NumPy."""
    m, n = scores.shape
    Z = np.full((m + 1, n + 1), alpha, np.float64)
    Z[:m, :n] = scores
    norm = -np.log(m + n)
    log_mu = np.r_[np.full(m, norm), np.log(n) + norm]
    log_nu = np.r_[np.full(n, norm), np.log(m) + norm]
    u, v = np.zeros(m + 1), np.zeros(n + 1)
    for _ in range(iters):
        u = log_mu - np_logsumexp(Z + v[None, :], 1)
        v = log_nu - np_logsumexp(Z + u[:, None], 0)
    return Z + u[:, None] + v[None, :] - norm


def test_sinkhorn_matches_numpy_reference(rng, x64):
    S = rng.normal(size=(7, 5)) * 3
    out = np.asarray(log_optimal_transport(S[None], 1.3, 50))[0]
    np.testing.assert_allclose(out, np_sinkhorn(S, 1.3, 50), atol=1e-10)


def test_sinkhorn_marginals(rng, x64):
    m, n = 6, 9
    S = rng.normal(size=(m, n)) * 2
    P = np.exp(np.asarray(log_optimal_transport(S, 0.5, 500)))
    np.testing.assert_allclose(P[:m].sum(1), 1.0, atol=1e-8)       # each real row: mass 1
    np.testing.assert_allclose(P[:, :n].sum(0), 1.0, atol=1e-8)    # each real column: mass 1
    np.testing.assert_allclose(P[m].sum(), n, atol=1e-6)           # dustbin row: n
    np.testing.assert_allclose(P[:, n].sum(), m, atol=1e-6)        # dustbin column: m


@pytest.mark.parametrize("dtype,tol", [(np.float32, 2e-5), (np.float64, 1e-10)])
def test_sinkhorn_padding_changes_nothing(rng, x64, dtype, tol):
    m, n, M, N = 5, 7, 16, 11
    S = (rng.normal(size=(m, n)) * 3).astype(dtype)
    ref = np.asarray(log_optimal_transport(S, 1.0, 100))
    Sp = (rng.normal(size=(M, N)) * 50).astype(dtype)  # junk in the padding
    Sp[:m, :n] = S
    out = np.asarray(log_optimal_transport(Sp, 1.0, 100, np.arange(M) < m, np.arange(N) < n))
    assert out.dtype == dtype
    np.testing.assert_allclose(out[:m, :n], ref[:m, :n], atol=tol)
    np.testing.assert_allclose(out[:m, -1], ref[:m, -1], atol=tol)
    np.testing.assert_allclose(out[-1, :n], ref[-1, :n], atol=tol)
    assert np.all(out[m:-1] == NEG) and np.all(out[:, n:-1] == NEG)


def test_sinkhorn_empty_side_and_gradients(rng):
    S = jnp.asarray(rng.normal(size=(2, 4, 6)), jnp.float32)
    mask0 = jnp.array([[True] * 4, [False] * 4])
    out = log_optimal_transport(S, 1.0, 20, mask0, jnp.ones((2, 6), bool))
    assert np.isfinite(np.asarray(out)).all()
    # no keypoint in A: every keypoint of B goes to the dustbin with probability 1
    np.testing.assert_allclose(np.exp(out[1, -1, :6]), 1.0, atol=1e-5)
    g = jax.grad(lambda s, a: log_optimal_transport(s, a, 20, mask0, jnp.ones((2, 6), bool))[0, :4, :6].sum(),
                 argnums=(0, 1))(S, jnp.float32(1.0))
    assert all(np.isfinite(np.asarray(x)).all() for x in g)


# ----------------------------------------------------------------------------- attention

def np_softmax(x, axis=-1):
    e = np.exp(x - x.max(axis, keepdims=True))
    return e / e.sum(axis, keepdims=True)


def qkv(rng, B=2, H=2, N=5, M=6, dh=4):
    return (rng.normal(size=(B, H, N, dh)), rng.normal(size=(B, H, M, dh)),
            rng.normal(size=(B, H, M, dh)))


def test_attention_modes_match_numpy(rng, x64):
    q, k, v = qkv(rng)
    d2 = rng.uniform(0, 0.5, size=(2, 5, 6))
    valid = np.array([[True, True, False, True, True], [True] * 5])
    mask = np.ones((2, 6), bool)
    base = np.einsum("bhnd,bhmd->bhnm", q, k) / 2.0
    sigma = 0.07
    ref = {
        "none": base,
        "probabilistic": base - np.where(valid[:, None, :, None], d2[:, None] / sigma, 0.0),
        "direct": (1 + np.where(valid[:, None, :, None], np.exp(-d2[:, None] / sigma), 0.0)) * base,
    }
    for mode, logits in ref.items():
        msg, alpha = A.attend(q, k, v, mask, mode, None if mode == "none" else d2, valid, sigma)
        np.testing.assert_allclose(alpha, np_softmax(logits), atol=1e-12)
        np.testing.assert_allclose(msg, np.einsum("bhnm,bhmd->bhnd", np_softmax(logits), v), atol=1e-12)
    # an uninformative row is plain attention in every mode
    for mode in ("direct", "probabilistic"):
        _, alpha = A.attend(q, k, v, mask, mode, d2, valid, sigma)
        np.testing.assert_allclose(alpha[0, :, 2], np_softmax(base)[0, :, 2], atol=1e-12)
    with pytest.raises(ValueError, match="mode"):
        A.attend(q, k, v, mask, "gaussian", d2, valid, sigma)


def test_attention_key_mask_and_no_keys(rng, x64):
    q, k, v = qkv(rng, M=8)
    mask = np.array([[True] * 6 + [False] * 2, [False] * 8])
    msg, alpha = A.attend(q, k, v, mask)
    assert np.all(np.asarray(alpha)[0, :, :, 6:] == 0)
    ref, _ = A.attend(q[:1], k[:1, :, :6], v[:1, :, :6], np.ones((1, 6), bool))
    np.testing.assert_allclose(msg[:1], ref, atol=1e-12)
    # junk in the padded keys changes nothing
    k2, v2 = k.copy(), v.copy()
    k2[:, :, 6:] *= 1e3
    v2[:, :, 6:] = np.nan
    msg2, _ = A.attend(q, k2, np.where(np.isnan(v2), 1e6, v2), mask)
    np.testing.assert_allclose(msg2[0], msg[0], atol=1e-12)
    np.testing.assert_array_equal(msg[1], 0.0)  # no valid key: zero message


@pytest.mark.parametrize("mode", A.MODES)
def test_attention_in_row_chunks_equals_attention_in_one_piece(rng, x64, mode):
    q, k, v = qkv(rng, B=2, H=2, N=12, M=9)
    mask = np.array([[True] * 7 + [False] * 2, [True] * 9])
    pred, keys = rng.uniform(size=(2, 12, 2)), rng.uniform(size=(2, 9, 2))
    metric = rng.normal(size=(2, 12, 2, 2))
    valid = rng.uniform(size=(2, 12)) > 0.3

    def d2_of_rows(rows):   # |M_i (x_j - p_i)|^2 for the rows given
        p, m = rows
        e = jnp.einsum("bnij,bnmj->bnmi", m, keys[:, None] - p[:, :, None])
        return jnp.sum(e * e, -1)

    prior = A.RowPrior((pred, metric), d2_of_rows, valid) if mode != "none" else None
    d2 = None if prior is None else prior.d2()
    np.testing.assert_allclose(A.RowPrior((pred, metric), d2_of_rows, valid).with_full().d2(), d2_of_rows((pred, metric)))
    ref, _ = A.attend(q, k, v, mask, mode, d2, valid, 0.05)
    for chunk in (1, 3, 4, 12):
        got = A.attend_in_chunks(q, k, v, mask, mode, prior, 0.05, chunk=chunk)
        np.testing.assert_allclose(got, ref, atol=1e-12)
    with pytest.raises(ValueError, match="chunk: expected a positive divisor of the 12 query rows"):
        A.attend_in_chunks(q, k, v, mask, mode, prior, 0.05, chunk=5)


def test_only_large_attention_is_chunked():
    assert A.chunk_rows_for(2048, 2048) == A.CHUNK_ROWS == 256
    assert A.chunk_rows_for(1536, 1536) == 256
    assert A.chunk_rows_for(1024, 1024) is None          # fits the cache: one piece is faster
    assert A.chunk_rows_for(2048, 512) is None
    assert A.chunk_rows_for(2000, 2048) is None          # 256 does not divide the rows


def test_small_sigma_attends_to_the_predicted_position(rng, x64):
    q, k, v = qkv(rng, B=1, H=1, N=5, M=30)
    d2 = rng.uniform(0.01, 0.3, size=(1, 5, 30))
    nearest = d2.argmin(-1)
    _, alpha = A.attend(q, k, v, np.ones((1, 30), bool), "probabilistic", d2, None, 1e-4)
    np.testing.assert_array_equal(np.asarray(alpha)[0, 0].argmax(-1), nearest[0])
    assert np.asarray(alpha)[0, 0].max(-1).min() > 0.99


def test_split_merge_heads_roundtrip(rng):
    x = jnp.asarray(rng.normal(size=(2, 7, 12)))
    h = A.split_heads(x, 3)
    assert h.shape == (2, 3, 7, 4)
    np.testing.assert_array_equal(h[:, 1, :, 2], x[:, :, 1 * 4 + 2])  # c = h * dh + d
    np.testing.assert_array_equal(A.merge_heads(h), x)


from jaxglue.sinkhorn import optimal_transport_scaling  # noqa: E402


@pytest.mark.parametrize("scale,tol", [(1.0, 2e-5), (5.0, 1e-4)])
def test_scaling_sinkhorn_agrees_with_log_domain(rng, scale, tol):
    S = jnp.asarray(rng.normal(size=(2, 60, 45)) * scale, jnp.float32)
    m0 = jnp.asarray(np.arange(60) < 52)[None].repeat(2, 0)
    m1 = jnp.asarray(np.arange(45) < 40)[None].repeat(2, 0)
    a = np.asarray(log_optimal_transport(S, 1.0, 100, m0, m1))
    b = np.asarray(optimal_transport_scaling(S, 1.0, 100, m0, m1))
    real = a > -30  # where probabilities are representable at all
    assert np.abs(a - b)[real].max() < tol
    assert np.all(b[:, 52:60] == NEG) and np.all(b[:, :, 40:45] == NEG)
    ga = jax.grad(lambda s: log_optimal_transport(s, 1.0, 100, m0, m1)[:, :52, :40].max(-1).sum())(S)
    gb = jax.grad(lambda s: optimal_transport_scaling(s, 1.0, 100, m0, m1)[:, :52, :40].max(-1).sum())(S)
    np.testing.assert_allclose(gb, ga, atol=5e-5)


def test_scaling_sinkhorn_matches_numpy_and_survives_large_scores(rng, x64):
    S = rng.normal(size=(7, 5)) * 3
    out = np.asarray(optimal_transport_scaling(S[None], 1.3, 50))[0]
    np.testing.assert_allclose(out, np_sinkhorn(S, 1.3, 50), atol=1e-9)
    big = jnp.asarray(rng.normal(size=(30, 30)) * 200, jnp.float32)  # far beyond exp's range
    out = np.asarray(optimal_transport_scaling(big, 1.0, 100))
    ref = np.asarray(log_optimal_transport(big, 1.0, 100))
    assert np.isfinite(out).all()
    # the kernel underflows below e^-87 of a row's best, so values differ there, not the argmax
    np.testing.assert_array_equal(out[:30, :30].argmax(1), ref[:30, :30].argmax(1))


# the scaling domain (the model's) in the slow suite (~14 s); the log domain here
@pytest.mark.parametrize("mode", [pytest.param("scaling", marks=pytest.mark.slow), "log"])
def test_sinkhorn_unroll_changes_the_loop_not_the_result(mode):
    """unroll = iterations per scan step (exports use 10); 3 leaves a remainder of 2 of 20."""
    rng = np.random.default_rng(4)
    scores = jnp.asarray(rng.normal(0, 2, (2, 9, 7)).astype(np.float32))
    m0 = jnp.asarray(np.arange(9)[None] < np.array([[9], [6]]))
    m1 = jnp.asarray(np.arange(7)[None] < np.array([[5], [7]]))
    ot = optimal_transport_scaling if mode == "scaling" else log_optimal_transport

    def loss(s, unroll):
        out = ot(s, 0.5, 20, m0, m1, unroll)
        return jnp.sum(jnp.where(out > NEG / 2, out, 0.0) ** 2), out

    grad = jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=1)
    (_, ref), g_ref = grad(scores, 1)
    for unroll in (3, 10):
        (_, out), g = grad(scores, unroll)
        np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-5)


from jaxglue.sinkhorn import optimal_transport_until_converged  # noqa: E402


@pytest.mark.slow  # ~20 s (six fixed-count compiles); the default suite keeps the tolerance and budget tests
def test_early_stop_sinkhorn_is_the_fixed_count_truncated_and_meets_its_tolerance(rng, x64):
    """Stopping is a rule on when, not a different iteration: each pair's result equals the
    fixed-count transport after its reported number of iterations, alone or in a batch; its
    real row marginals are within the tolerance and its columns exact; a tighter tolerance
    runs longer and lands closer to the converged answer; padding holds NEG."""
    S = rng.normal(size=(2, 40, 33)) * 3
    S[1] *= 2  # a sharper pair converges more slowly
    m0 = np.arange(40)[None] < np.array([[40], [31]])
    m1 = np.arange(33)[None] < np.array([[33], [27]])
    converged = np.asarray(log_optimal_transport(S, 1.0, 3000, m0, m1))
    prev_iters, prev_err = np.zeros(2), np.full(2, np.inf)
    for tol in (1e-2, 1e-4, 1e-6):
        out, iters = optimal_transport_until_converged(S, 1.0, 2000, tol, m0, m1)
        out, iters = np.asarray(out), np.asarray(iters)
        assert iters.shape == (2,) and np.all(prev_iters < iters) and np.all(iters < 2000)
        for b, (m, n) in enumerate(((40, 33), (31, 27))):
            alone, it_alone = optimal_transport_until_converged(S[b], 1.0, 2000, tol, m0[b], m1[b])
            assert int(it_alone) == iters[b]
            np.testing.assert_allclose(out[b], np.asarray(alone), atol=1e-12)
            fixed = np.asarray(optimal_transport_scaling(S[b:b + 1], 1.0, int(iters[b]), m0[b:b + 1], m1[b:b + 1]))
            np.testing.assert_allclose(out[b], fixed[0], atol=1e-12)
            P = np.exp(out[b])  # real rows and columns of P sum to 1 (padding holds NEG)
            np.testing.assert_allclose(P[:m, :n].sum(1) + P[:m, -1], 1.0, rtol=tol * 1.01)
            np.testing.assert_allclose(P[:m, :n].sum(0) + P[-1, :n], 1.0, atol=1e-10)
            assert np.all(out[b, m:-1] == NEG)
            real = converged[b] > -30
            err = np.abs(out[b] - converged[b])[real].max()
            assert err < prev_err[b]
            prev_err[b] = err
        prev_iters = iters
    assert np.all(prev_err < 1e-4)


def test_early_stop_sinkhorn_stops_at_its_budget_and_refuses_no_tolerance(rng):
    S = jnp.asarray(rng.normal(size=(1, 20, 20)) * 5, jnp.float32)
    out, iters = jax.jit(optimal_transport_until_converged, static_argnums=(2, 3))(S, 1.0, 3, 1e-9)
    assert iters.tolist() == [3]
    np.testing.assert_allclose(out, optimal_transport_scaling(S, 1.0, 3), atol=1e-6)
    for bad in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="tolerance"):
            optimal_transport_until_converged(S, 1.0, 10, bad)
    # far beyond float32's range in the scaling domain: the log domain answers, full count
    big = jnp.asarray(rng.normal(size=(1, 30, 30)) * 300, jnp.float32)
    out, iters = optimal_transport_until_converged(big, 1.0, 50, 1e-3)
    assert iters.tolist() == [50] and np.isfinite(np.asarray(out)).all()
    np.testing.assert_allclose(out, log_optimal_transport(big, 1.0, 50), atol=1e-4)
