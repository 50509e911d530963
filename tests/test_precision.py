"""bf16 matrix products (the fast CPU path): values and gradients against NumPy, the float32
path untouched, and the bf16 model against the float32 model."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxglue
from jaxglue import precision
from jaxglue.model import MatcherConfig, init_variables
from jaxglue.training import TrainConfig, chunked_value_and_grad


def bf16_round(x) -> np.ndarray:
    """x rounded to bfloat16, as float64 (the exact values the bf16 product sees)."""
    return np.asarray(jnp.asarray(x, jnp.float32).astype(jnp.bfloat16)).astype(np.float64)


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_bf16_products_are_exact_products_of_rounded_inputs(rng):
    x = rng.normal(size=(3, 50, 40)).astype(np.float32)
    w = rng.normal(size=(40, 30)).astype(np.float32)
    y = precision.matmul(x, w, "bfloat16")
    assert y.dtype == jnp.float32
    # float32 accumulation of bf16 inputs: the float64 product of the rounded inputs to ~1e-6
    assert rel_err(y, bf16_round(x) @ bf16_round(w)) < 1e-5
    a = rng.normal(size=(2, 3, 20, 16)).astype(np.float32)
    b = rng.normal(size=(2, 3, 16, 24)).astype(np.float32)
    bt = np.swapaxes(b, -1, -2).copy()
    ref = bf16_round(a) @ bf16_round(b)
    assert rel_err(precision.bmm(a, b, "bfloat16"), ref) < 1e-5
    assert rel_err(precision.bmm(a, bt, "bfloat16", transpose_b=True), ref) < 1e-5
    # and bf16 really rounds: the error against the float32 product is ~2^-9, not 0
    assert 1e-4 < rel_err(y, x.astype(np.float64) @ w) < 2e-2


def test_bf16_gradients_match_numpy(rng):
    x = rng.normal(size=(2, 64, 48)).astype(np.float32)
    w = rng.normal(size=(48, 32)).astype(np.float32)
    g = rng.normal(size=(2, 64, 32)).astype(np.float32)
    dx, dw = jax.grad(lambda x, w: jnp.sum(g * precision.matmul(x, w, "bfloat16")), (0, 1))(x, w)
    assert dx.dtype == jnp.float32 and dw.dtype == jnp.float32
    xr, wr, gr = bf16_round(x), bf16_round(w), bf16_round(g)
    # gradients are bf16 products rounded to bf16 once: relative error <= 2^-8
    assert rel_err(dx, gr @ wr.T) < 8e-3
    assert rel_err(dw, np.einsum("bnk,bnf->kf", xr, gr)) < 8e-3

    a = rng.normal(size=(2, 1, 40, 16)).astype(np.float32)
    b = rng.normal(size=(2, 1, 16, 24)).astype(np.float32)
    bt = np.swapaxes(b, -1, -2).copy()
    ga = rng.normal(size=(2, 1, 40, 24)).astype(np.float32)
    ar, br, gar = bf16_round(a), bf16_round(b), bf16_round(ga)
    da, db = jax.grad(lambda a, b: jnp.sum(ga * precision.bmm(a, b, "bfloat16")), (0, 1))(a, b)
    assert rel_err(da, gar @ np.swapaxes(br, -1, -2)) < 8e-3
    assert rel_err(db, np.swapaxes(ar, -1, -2) @ gar) < 8e-3
    da, dbt = jax.grad(lambda a, b: jnp.sum(ga * precision.bmm(a, b, "bfloat16", transpose_b=True)), (0, 1))(a, bt)
    assert rel_err(da, gar @ np.swapaxes(br, -1, -2)) < 8e-3
    assert rel_err(dbt, np.swapaxes(gar, -1, -2) @ ar) < 8e-3


def test_float32_path_is_the_plain_product(rng, x64):
    x, w = rng.normal(size=(5, 7)), rng.normal(size=(7, 3))
    y = precision.matmul(x, w)
    assert y.dtype == jnp.float64  # the inputs' own dtype, not forced to float32
    np.testing.assert_allclose(y, x @ w, rtol=1e-13)
    g = jax.grad(lambda w: jnp.sum(precision.matmul(x, w) ** 2))(w)
    np.testing.assert_allclose(g, 2 * x.T @ (x @ w), rtol=1e-12)
    with pytest.raises(ValueError, match="compute_dtype"):
        precision.matmul(x, w, "float16")


def test_config_and_params_switch_dtype():
    with pytest.raises(ValueError, match="MatcherConfig.compute_dtype"):
        MatcherConfig(compute_dtype="float16")
    p = jaxglue.init(MatcherConfig(descriptor_dim=32, model_dim=32, layers=1), 0)
    assert p.config.compute_dtype == "auto"  # the default: resolved per machine
    q = p.with_compute_dtype("bfloat16")
    assert q.config.compute_dtype == "bfloat16" and q.variables is p.variables
    assert dataclasses.replace(q.config, compute_dtype="auto") == p.config
    with pytest.raises(ValueError, match="compute_dtype"):
        p.with_compute_dtype("int8")


CPUINFO_AMX = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_bf16 amx_tile
processor\t: 1
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_bf16 amx_tile
"""
CPUINFO_AVX512F = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\nflags\t\t: fpu avx2 avx512f\n"


def test_cpuinfo_flags_decide_native_bf16():
    amx, plain = precision.parse_cpuinfo(CPUINFO_AMX), precision.parse_cpuinfo(CPUINFO_AVX512F)
    assert amx.name == "Intel(R) Xeon(R) Platinum 8480+" and amx.native_bf16
    assert "amx_bf16" in amx.describe() and "avx512_bf16" in amx.describe()
    assert plain.name == "Intel(R) Xeon(R) Processor @ 2.00GHz" and not plain.native_bf16
    assert precision.parse_cpuinfo("flags : avx512_bf16\n").native_bf16  # AVX512-BF16 without AMX
    assert not precision.parse_cpuinfo("").native_bf16  # unknown CPU: not native
    here = precision.cpu_info()  # this machine, read from /proc/cpuinfo where there is one
    assert here.name and here.native_bf16 == any(f in here.flags for f in precision.BF16_FLAGS)


def test_auto_resolves_to_bf16_only_on_cpus_with_bf16_units():
    amx, plain = precision.parse_cpuinfo(CPUINFO_AMX), precision.parse_cpuinfo(CPUINFO_AVX512F)
    resolve = precision.resolve_compute_dtype
    assert resolve("auto", amx, "cpu", env={}) == "bfloat16"
    assert resolve("auto", plain, "cpu", env={}) == "float32"
    assert resolve("auto", amx, "gpu", env={}) == "float32"  # bf16 path measured on CPUs only
    # the environment override wins over detection, explicit dtypes over everything
    assert resolve("auto", amx, "cpu", env={"JAXGLUE_COMPUTE_DTYPE": "float32"}) == "float32"
    assert resolve("auto", plain, "cpu", env={"JAXGLUE_COMPUTE_DTYPE": "bfloat16"}) == "bfloat16"
    assert resolve("float32", amx, "cpu", env={"JAXGLUE_COMPUTE_DTYPE": "bfloat16"}) == "float32"
    assert resolve("bfloat16", plain, "cpu", env={}) == "bfloat16"
    with pytest.raises(ValueError, match="JAXGLUE_COMPUTE_DTYPE"):
        resolve("auto", plain, "cpu", env={"JAXGLUE_COMPUTE_DTYPE": "fp16"})
    with pytest.raises(ValueError, match="compute_dtype"):
        resolve("float16", plain, "cpu", env={})
    # the suite itself runs "auto" as float32 (tests/conftest.py)
    assert resolve("auto") == "float32" and "JAXGLUE_COMPUTE_DTYPE=float32" in precision.describe_compute_dtype("auto")


@pytest.mark.parametrize("forced", ["float32", "bfloat16"])
def test_an_auto_model_runs_what_auto_resolves_to(rng, monkeypatch, forced):
    """The model resolves "auto" when it is traced: its output is exactly the resolved dtype's."""
    from jaxglue.api import pad_pair
    from jaxglue.model import forward

    monkeypatch.setenv("JAXGLUE_COMPUTE_DTYPE", forced)
    p = jaxglue.init(MatcherConfig(descriptor_dim=64, model_dim=64, layers=1, sinkhorn_iterations=20), 0)
    kpts, desc, prior, size = structured_pair(rng, n=40)
    batch, _ = pad_pair(p, kpts, desc, prior, image_size=size)
    auto = forward(p, batch)
    np.testing.assert_array_equal(auto, forward(p.with_compute_dtype(forced), batch))
    other = {"float32": "bfloat16", "bfloat16": "float32"}[forced]
    assert np.abs(np.asarray(auto) - np.asarray(forward(p.with_compute_dtype(other), batch))).max() > 0


def test_load_runs_auto_unless_asked(tmp_path):
    p = jaxglue.init(MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, compute_dtype="bfloat16"), 0)
    ck = jaxglue.save(p, tmp_path / "m")
    assert jaxglue.load(ck).config.compute_dtype == "auto"
    assert jaxglue.load(ck, compute_dtype=None).config.compute_dtype == "bfloat16"  # as trained
    assert jaxglue.load(ck, compute_dtype="float32").config.compute_dtype == "float32"
    with pytest.raises(ValueError, match="compute_dtype"):
        jaxglue.load(ck, compute_dtype="fp16")


def structured_pair(rng, n=96, C=64):
    from jaxglue.prior import prior_from_homography

    size = (480, 640)
    kA = rng.uniform([20, 20], [620, 460], size=(n, 2))
    kB = kA + [5.0, -3.0] + rng.normal(0, 0.5, size=(n, 2))
    dA = rng.normal(size=(n, C))
    dB = dA + 0.3 * rng.normal(size=(n, C))
    H = np.array([[1, 0, 5.0], [0, 1, -3.0], [0, 0, 1]])
    return (kA, kB), (dA, dB), prior_from_homography(kA, kB, H, size, size), size


def test_bf16_model_agrees_with_float32_model(rng):
    """Same weights, bf16 products: close, not equal (float32 stays the bit-exact default)."""
    # descriptors as given: an untrained model matches the structured pair only at their scale
    cfg = MatcherConfig(descriptor_dim=64, model_dim=64, layers=2, sinkhorn_iterations=50, compute_dtype="float32",
                        descriptor_norm="none")
    p32 = jaxglue.init(cfg, 0)
    p16 = p32.with_compute_dtype("bfloat16")
    kpts, desc, prior, size = structured_pair(rng)
    r32 = jaxglue.match(p32, kpts, desc, prior, image_size=size, return_log_assignment=True)
    r16 = jaxglue.match(p16, kpts, desc, prior, image_size=size, return_log_assignment=True)
    assert np.mean(r16.matches0 == r32.matches0) >= 0.95
    assert np.mean(r16.matches0 == np.arange(len(kpts[0]))) >= 0.9  # and bf16 still matches
    big = r32.log_assignment > np.log(1e-2)
    diff = np.abs(r16.log_assignment - r32.log_assignment)[big]
    assert 1e-5 < diff.max() < 0.5


@pytest.mark.slow  # ~20 s (bf16 and float32 gradients compiled); python -m pytest -m slow
def test_bf16_training_gradient_points_like_float32(rng):
    """Mixed-precision gradients of the projection loss: cosine > 0.99 with the float32 ones."""
    from jaxglue.data.pairs import TrainingBatch
    from jaxglue.model import PairBatch

    cfg = MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, sinkhorn_iterations=20,
                        keypoint_encoder_layers=(16, 32))
    (kA, kB), (dA, dB), pr, size = structured_pair(rng, n=48, C=32)
    f32 = lambda x: jnp.asarray(x, jnp.float32)[None]
    n = len(kA)
    pairs = PairBatch(f32(kA), f32(kB), f32(dA), f32(dB), jnp.ones((1, n)), jnp.ones((1, n)),
                      jnp.ones((1, n), bool), jnp.ones((1, n), bool), f32(size), f32(size),
                      jax.tree.map(lambda x: jnp.asarray(x)[None], pr))
    gt = jnp.arange(n, dtype=jnp.int32)[None]
    dist = jnp.where(jnp.eye(n, dtype=bool), 0.5, jnp.inf)[None].astype(jnp.float32)
    batch = TrainingBatch(pairs, gt, gt, dist)
    v = init_variables(cfg, jax.random.PRNGKey(0))
    grads = jax.jit(chunked_value_and_grad, static_argnums=(1, 2))
    l32, g32 = grads(v, cfg, TrainConfig(microbatch=0), batch)
    l16, g16 = grads(v, dataclasses.replace(cfg, compute_dtype="bfloat16"), TrainConfig(microbatch=0), batch)
    a = np.concatenate([np.ravel(x) for x in jax.tree.leaves(g32)])
    b = np.concatenate([np.ravel(x) for x in jax.tree.leaves(g16)])
    assert np.isfinite(b).all() and all(x.dtype == jnp.float32 for x in jax.tree.leaves(g16))
    assert abs(float(l16) - float(l32)) < 0.02 * abs(float(l32))
    assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99
    assert np.abs(a - b).max() > 1e-4 * np.abs(a).max()  # and the bf16 path was really taken
