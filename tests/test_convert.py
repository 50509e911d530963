"""SuperGlue import: a random state dict with the public key names, against a NumPy forward."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxglue
from jaxglue import convert, losses, model
from test_sinkhorn_attention import np_sinkhorn

SIZE = (480, 640)
ENC = (32, 64, 128, 256)


def random_superglue_state(rng, D=64, L=2) -> dict[str, np.ndarray]:
    """A SuperGlue-shaped state dict (Conv1d k=1 weights, BatchNorm running stats)."""
    sd = {}

    def conv(name, out, inp):
        sd[name + ".weight"] = (rng.normal(size=(out, inp, 1)) / np.sqrt(inp)).astype(np.float32)
        sd[name + ".bias"] = (0.1 * rng.normal(size=out)).astype(np.float32)

    def bn(name, c):
        sd[name + ".weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
        sd[name + ".bias"] = (0.1 * rng.normal(size=c)).astype(np.float32)
        sd[name + ".running_mean"] = (0.1 * rng.normal(size=c)).astype(np.float32)
        sd[name + ".running_var"] = rng.uniform(0.5, 2.0, c).astype(np.float32)
        sd[name + ".num_batches_tracked"] = np.array(1000)

    chans = (3, *ENC, D)
    for n in range(len(chans) - 1):
        conv(f"kenc.encoder.{3 * n}", chans[n + 1], chans[n])
        if n < len(chans) - 2:
            bn(f"kenc.encoder.{3 * n + 1}", chans[n + 1])
    for i in range(2 * L):
        p = f"gnn.layers.{i}"
        for j in range(3):
            conv(f"{p}.attn.proj.{j}", D, D)
        conv(f"{p}.attn.merge", D, D)
        conv(f"{p}.mlp.0", 2 * D, 2 * D)
        bn(f"{p}.mlp.1", 2 * D)
        conv(f"{p}.mlp.3", D, 2 * D)
    conv("final_proj", D, D)
    sd["bin_score"] = np.array(1.3, np.float32)
    return sd


def np_superglue(sd, kpts0, kpts1, desc0, desc1, scores0, scores1, size, heads=4, iters=100):
    """SuperGlue's published forward pass in NumPy, channels first, BatchNorm in eval mode."""
    f64 = {k: np.asarray(v, np.float64) for k, v in sd.items()}

    def conv(x, name):
        return f64[name + ".weight"][:, :, 0] @ x + f64[name + ".bias"][:, None]

    def bn(x, name):
        g, b = f64[name + ".weight"][:, None], f64[name + ".bias"][:, None]
        mu, var = f64[name + ".running_mean"][:, None], f64[name + ".running_var"][:, None]
        return g * (x - mu) / np.sqrt(var + 1e-5) + b

    def kenc(kpts, s):
        H, W = size
        x = np.concatenate([((kpts - [W / 2, H / 2]) / (0.7 * max(W, H))).T, s[None]], 0)
        n = len(ENC) + 1
        for i in range(n):
            x = conv(x, f"kenc.encoder.{3 * i}")
            if i < n - 1:
                x = np.maximum(bn(x, f"kenc.encoder.{3 * i + 1}"), 0)
        return x

    def attn(p, x, src):
        D = x.shape[0]
        dh = D // heads
        q = conv(x, f"{p}.attn.proj.0").reshape(dh, heads, -1)
        k = conv(src, f"{p}.attn.proj.1").reshape(dh, heads, -1)
        v = conv(src, f"{p}.attn.proj.2").reshape(dh, heads, -1)
        s = np.einsum("dhn,dhm->hnm", q, k) / dh**0.5
        a = np.exp(s - s.max(-1, keepdims=True))
        a /= a.sum(-1, keepdims=True)
        msg = np.einsum("hnm,dhm->dhn", a, v).reshape(D, -1)
        msg = conv(msg, f"{p}.attn.merge")
        h = np.maximum(bn(conv(np.concatenate([x, msg], 0), f"{p}.mlp.0"), f"{p}.mlp.1"), 0)
        return conv(h, f"{p}.mlp.3")

    d0 = desc0.T + kenc(kpts0, scores0)
    d1 = desc1.T + kenc(kpts1, scores1)
    n_layers = len({k.split(".")[2] for k in sd if k.startswith("gnn.layers.")})
    for i in range(n_layers):
        p = f"gnn.layers.{i}"
        s0, s1 = (d0, d1) if i % 2 == 0 else (d1, d0)
        d0, d1 = d0 + attn(p, d0, s0), d1 + attn(p, d1, s1)
    m0, m1 = conv(d0, "final_proj"), conv(d1, "final_proj")
    S = m0.T @ m1 / m0.shape[0] ** 0.5
    return np_sinkhorn(S, float(sd["bin_score"]), iters)


def test_head_permutation():
    perm = convert.head_permutation(8, 4)  # dh = 2
    # jaxglue channel h * 2 + d holds SuperGlue channel d * 4 + h
    np.testing.assert_array_equal(perm, [0, 4, 1, 5, 2, 6, 3, 7])


@pytest.mark.parametrize("D,L", [(64, 2), (128, 3)])
def test_imported_superglue_matches_numpy_forward(rng, D, L, tmp_path):
    sd = random_superglue_state(rng, D, L)
    np.savez(tmp_path / "sg.npz", **sd)
    params = convert.from_superglue(convert.read_state_dict(tmp_path / "sg.npz"))
    c = params.config
    assert (c.layers, c.heads, c.model_dim, c.attention, c.mlp_norm) == (L, 4, D, "none", "none")
    n0, n1 = 37, 29
    k0 = rng.uniform([0, 0], [639, 479], (n0, 2))
    k1 = rng.uniform([0, 0], [639, 479], (n1, 2))
    d0, d1 = rng.normal(size=(n0, D)), rng.normal(size=(n1, D))
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    s0, s1 = rng.uniform(0, 1, n0), rng.uniform(0, 1, n1)
    ref = np_superglue(sd, k0, k1, d0, d1, s0, s1, SIZE)
    out = jaxglue.match(params, (k0, k1), (d0, d1), None, image_size=SIZE, scores=(s0, s1),
                        return_log_assignment=True)
    assert np.abs(out.log_assignment - ref).max() < 1e-4, np.abs(out.log_assignment - ref).max()


@pytest.mark.slow  # ~15 s (fine-tuning steps); python -m pytest -m slow
def test_imported_model_fine_tunes_with_prior(rng, tmp_path):
    sd = random_superglue_state(rng, 64, 1)
    params = convert.with_prior(convert.from_superglue(sd), "probabilistic", sigma_init=0.05)
    assert params.config.attention == "probabilistic" and params.config.heads == 4
    np.testing.assert_allclose(model.sigmas(params), 0.05, rtol=1e-6)
    n = 24
    k0 = rng.uniform([50, 50], [590, 430], (n, 2))
    k1 = k0 + [3.0, -2.0]
    d0 = rng.normal(size=(n, 64))
    d1 = d0 + 1.5 * rng.normal(size=(n, 64))  # hard enough that the loss has room to fall
    pr = jaxglue.prior_from_homography(k0, k1, np.array([[1, 0, 3.0], [0, 1, -2.0], [0, 0, 1]]), SIZE, SIZE)
    f32 = lambda x: jnp.asarray(x, jnp.float32)[None]  # noqa: E731
    batch = model.PairBatch(f32(k0), f32(k1), f32(d0), f32(d1), jnp.ones((1, n)), jnp.ones((1, n)),
                            jnp.ones((1, n), bool), jnp.ones((1, n), bool), f32(SIZE), f32(SIZE),
                            jax.tree.map(lambda x: jnp.asarray(x)[None], pr))
    gt = jnp.arange(n, dtype=jnp.int32)[None]

    def loss_fn(variables):
        lp = model.forward(jaxglue.MatcherParams(variables, params.config), batch)
        return losses.matching_loss(lp, gt, gt, batch.mask0, batch.mask1).mean()

    import optax

    opt = optax.adam(1e-3)
    variables, state = params.variables, opt.init(params.variables)
    loss_and_grad = jax.jit(jax.value_and_grad(loss_fn))  # one compile, not op-by-op dispatch
    first = float(loss_and_grad(variables)[0])
    for _ in range(5):
        _, g = loss_and_grad(variables)
        upd, state = opt.update(g, state)
        variables = optax.apply_updates(variables, upd)
    last = float(loss_and_grad(variables)[0])
    assert last < 0.95 * first, (first, last)
    assert not np.allclose(variables["params"]["log_sigma"], params.variables["params"]["log_sigma"])
    # the converted checkpoint round-trips through save/load
    tuned = jaxglue.MatcherParams(variables, params.config)
    loaded = jaxglue.load(jaxglue.save(tuned, tmp_path / "tuned"))
    np.testing.assert_array_equal(loaded.variables["params"]["log_sigma"], variables["params"]["log_sigma"])


def test_convert_cli_and_bad_input(rng, tmp_path, capsys):
    sd = random_superglue_state(rng, 64, 1)
    np.savez(tmp_path / "sg.npz", **sd)
    assert convert.main([str(tmp_path / "sg.npz"), str(tmp_path / "out")]) == 0
    assert jaxglue.load(tmp_path / "out").config.heads == 4
    del sd["final_proj.weight"]
    with pytest.raises(ValueError, match="missing key 'final_proj.weight'"):
        convert.from_superglue(sd)
    with pytest.raises(ValueError, match="expected gnn.layers"):
        convert.from_superglue({"bin_score": np.array(1.0)})
    with pytest.raises(ValueError, match="no such file"):
        convert.read_state_dict(tmp_path / "nope.pth")
    (tmp_path / "w.bin").write_bytes(b"x")
    with pytest.raises(ValueError, match="expected a .npz"):
        convert.read_state_dict(tmp_path / "w.bin")
    assert convert.main([str(tmp_path / "w.bin"), str(tmp_path / "o2")]) == 2
    assert "error:" in capsys.readouterr().err


def test_with_descriptor_dim_keeps_every_weight_but_the_input_projection(rng):
    from flax import traverse_util

    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=64, layers=1, keypoint_encoder_layers=(16, 32))
    src = jaxglue.init(cfg, 0)
    flat_src = traverse_util.flatten_dict(src.variables, sep="/")
    # 32 -> 64 = model_dim: the projection goes, everything else is the same array
    same, fresh = convert.with_descriptor_dim(src, 64)
    flat = traverse_util.flatten_dict(same.variables, sep="/")
    assert same.config.descriptor_dim == 64 and fresh == []
    assert set(flat) == set(flat_src) - {"params/input_proj/kernel", "params/input_proj/bias"}
    for name, leaf in flat.items():
        np.testing.assert_array_equal(leaf, flat_src[name])
    # 64 -> 48: a new projection of the new shape, initialised fresh; the rest carried over
    back, fresh = convert.with_descriptor_dim(same, 48, key=1)
    flat_back = traverse_util.flatten_dict(back.variables, sep="/")
    assert sorted(fresh) == ["params/input_proj/bias", "params/input_proj/kernel"]
    assert flat_back["params/input_proj/kernel"].shape == (48, 64)
    for name, leaf in flat.items():
        np.testing.assert_array_equal(flat_back[name], leaf)
    # and the result is a working model for the new descriptors
    n = 16
    k0 = rng.uniform([20, 20], [620, 460], (n, 2))
    d = rng.normal(size=(n, 48))
    out = jaxglue.match(back, (k0, k0 + 2.0), (d, d), None, image_size=SIZE, threshold=0.0)
    assert out.matches0.shape == (n,) and np.isfinite(out.matching_scores0).all()
    with pytest.raises(ValueError, match="descriptor_dim"):
        convert.with_descriptor_dim(src, 0)


def test_with_assignment_prior_keeps_every_weight_and_starts_at_its_init(rng):
    """Fine-tuning a model with the score-level prior: every weight carries over, the new
    log (weight, dof) starts at the requested values, and a prior-free call is unchanged."""
    from flax import traverse_util

    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, keypoint_encoder_layers=(16,),
                                sinkhorn_iterations=20)
    src = jaxglue.init(cfg, 0)
    out = convert.with_assignment_prior(src, 0.5, 3.0)
    assert out.config.assignment_prior and out.config.assignment_prior_weight_init == 0.5
    flat_src = traverse_util.flatten_dict(src.variables, sep="/")
    flat = traverse_util.flatten_dict(out.variables, sep="/")
    assert set(flat) - set(flat_src) == {"params/log_assignment_prior"}
    np.testing.assert_allclose(np.exp(flat["params/log_assignment_prior"]), [0.5, 3.0], rtol=1e-6)
    for name, leaf in flat_src.items():
        np.testing.assert_array_equal(flat[name], leaf)
    k0 = rng.uniform([20, 20], [620, 460], (16, 2))
    d = rng.normal(size=(16, 32))
    a = jaxglue.match(src, (k0, k0 + 2.0), (d, d), None, image_size=SIZE, return_log_assignment=True)
    b = jaxglue.match(out, (k0, k0 + 2.0), (d, d), None, image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(a.log_assignment, b.log_assignment, atol=1e-6)
    with pytest.raises(ValueError, match="already has the assignment prior"):
        convert.with_assignment_prior(out)
    with pytest.raises(ValueError, match="no prior"):
        convert.with_assignment_prior(jaxglue.init(dataclasses.replace(cfg, attention="none", heads=4), 0))


def test_with_descriptor_skip_keeps_every_weight_and_starts_at_its_init(rng, tmp_path):
    """Fine-tuning a model with the descriptor-similarity term: every weight carries over, the
    new log scale starts at the requested value, the scores move by a * (cos - 1) only."""
    from flax import traverse_util

    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, keypoint_encoder_layers=(16,),
                                sinkhorn_iterations=20)
    src = jaxglue.init(cfg, 0)
    out = convert.with_descriptor_skip(src, 4.0)
    assert out.config.descriptor_skip and out.config.descriptor_skip_init == 4.0
    flat_src = traverse_util.flatten_dict(src.variables, sep="/")
    flat = traverse_util.flatten_dict(out.variables, sep="/")
    assert set(flat) - set(flat_src) == {"params/log_descriptor_skip"}
    np.testing.assert_allclose(np.exp(flat["params/log_descriptor_skip"]), 4.0, rtol=1e-6)
    for name, leaf in flat_src.items():
        np.testing.assert_array_equal(flat[name], leaf)
    # identical descriptors (cos = 1) leave the scores, hence log P, as they were
    k0 = rng.uniform([20, 20], [620, 460], (16, 2))
    d = np.repeat(rng.normal(size=(1, 32)), 16, axis=0)
    a = jaxglue.match(src, (k0, k0 + 2.0), (d, d), None, image_size=SIZE, return_log_assignment=True)
    b = jaxglue.match(out, (k0, k0 + 2.0), (d, d), None, image_size=SIZE, return_log_assignment=True)
    np.testing.assert_allclose(a.log_assignment, b.log_assignment, atol=1e-5)
    # saved and loaded, the field and the weight survive
    back = jaxglue.load(jaxglue.save(out, tmp_path / "skip"))
    assert back.config == out.config
    with pytest.raises(ValueError, match="already has the descriptor skip"):
        convert.with_descriptor_skip(out)
