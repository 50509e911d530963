"""Speed of ``jaxglue.match`` and of training on this machine (not a test: run it by hand).

    python benchmarks/match_speed.py                       # everything below, ~20 min on 2 cores
    python benchmarks/match_speed.py --only breakdown --keypoints 512 2048   # both dtypes, ~3 min
    python benchmarks/match_speed.py --only sweep --keypoints 512 --layers 2 9
    python benchmarks/match_speed.py --out bench.json      # also write the results as JSON

Sections (``--only`` picks some); sweep, breakdown, batch and train run once per
``--compute-dtype`` (default: float32 and bfloat16, see ``jaxglue.precision``):

* ``sweep``: median ms/pair of ``jaxglue.match`` end to end (NumPy in, matches out) after
  warm-up, first-call (compile) time separately; one factor at a time around the reference
  (N = 512, L = 2, probabilistic prior, 100 Sinkhorn iterations), or the full grid with
  ``--grid``: N x L x attention x iterations.
* ``breakdown``: one match of ``--model`` (default: the shipped SIFT model) at each
  ``--keypoints`` N, split into host-side checks and padding, host<->device copy, the encoders,
  the prior's distance matrices, each attention step, and inside one cross step its q/k/v
  projections, q.k logits, prior bias + mask + softmax, alpha.v and merge + MLP; final
  projection + score matrix, Sinkhorn (fixed count and to the model's tolerance), match
  extraction -- each jitted and timed alone on device arrays, with its GEMM floor (FLOPs at the
  machine's 2048^3 matmul rate in that dtype) -- and, in situ inside the whole compiled forward
  (where XLA fuses across parts), the cost of one layer and of Sinkhorn's iterations.
* ``batch``: throughput of ``jaxglue.match_batch`` for B = 1, 4, 8, 16 against B single calls.
* ``train``: the training step (projection loss, Adam) at N = 512, L = 2, batch 8, pairs/s.
* ``compile``: compilations of ``jaxglue.match`` over a sweep of keypoint counts (one per
  bucket pair expected, none on repeats).
* ``memory``: peak memory of a match at N = 2048 (XLA's buffer plan and the process's peak RSS,
  measured in a fresh subprocess).
* ``sparse``: a top-k cross step (each query attends only to the k keys nearest its predicted
  position) against the dense step, at each ``--keypoints`` >= 1024 and k = 32 / 64 / 128: the
  top-k selection (``lax.top_k`` on the prior distances), the sparse step (gathered keys and
  values), the dense step (``jaxglue.attention.attend``), and the share of the prior's own
  weight softmax_j(-d2_ij / sigma) that falls outside the top k (the shipped model's cross
  sigma; keypoints uniform in 640 x 480, predictions 3 px off), i.e. what the sparse step drops.

Every time is a median over ``--repeats`` calls after 2 warm-up calls; inputs are random (the
cost does not depend on the values). Compare numbers only within one run on one machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import platform
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

import jaxglue

SIZE = (480, 640)
SECTIONS = ("sweep", "breakdown", "batch", "train", "compile", "memory", "sparse")


def reference_config(**kw) -> jaxglue.MatcherConfig:
    base = dict(descriptor_dim=256, model_dim=256, layers=2, heads=1, attention="probabilistic",
                sinkhorn_iterations=100, compute_dtype="float32")
    base.update(kw)
    if base["attention"] == "none" and "heads" not in kw:
        base["heads"] = 4  # the SuperGlue configuration
    return jaxglue.MatcherConfig(**base)


def random_pair(cfg: jaxglue.MatcherConfig, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    kA = rng.uniform([0, 0], [639, 479], (n, 2)).astype(np.float32)
    kB = np.clip(kA + rng.normal(0, 3, (n, 2)), 0, 479).astype(np.float32)
    dA = rng.normal(size=(n, cfg.descriptor_dim)).astype(np.float32)
    dB = (dA + 0.3 * rng.normal(size=dA.shape)).astype(np.float32)
    prior = jaxglue.prior_from_homography(kA, kB, np.eye(3), SIZE, SIZE) if cfg.uses_prior else None
    return (kA, kB), (dA, dB), prior


def tum_pair(cfg: jaxglue.MatcherConfig, n: int, data: Path, gap: int = 3):
    """A real pair: TUM frames 0 and `gap` of `data`, the top n keypoints of the features the
    model takes (SIFT for 128-d, ORB for 256-d descriptors) with random fill-in to exactly n,
    the prior from depth and the GT pose. None when `data` is not there."""
    from jaxglue.data.tum_format import read_tum_sequence
    from jaxglue.features import DESCRIPTOR_DIM, FeatureConfig, extract
    from jaxglue.geometry import relative_pose_from_world

    if not (data / "rgb.txt").is_file() and not (data / "associated.txt").is_file():
        return None
    extractor = next((e for e, c in DESCRIPTOR_DIM.items() if c == cfg.descriptor_dim), None)
    if extractor is None:
        return None
    seq = read_tum_sequence(data)
    fcfg = FeatureConfig(extractor=extractor, max_keypoints=n, fill_random=True)
    fA, fB = (extract(seq.image(i), fcfg, np.random.default_rng(i)) for i in (0, gap))
    T_AB = relative_pose_from_world(seq.frames[0].pose, seq.frames[gap].pose)
    prior = jaxglue.prior_from_depth(fA.kpts, fB.kpts, seq.depth(0), seq.depth(gap), seq.K, seq.K, T_AB)
    return (fA.kpts, fB.kpts), (fA.desc, fB.desc), prior, seq.image_size


def median_time(fn, repeats: int, warmup: int = 2) -> tuple[float, float]:
    """(first call s, median of `repeats` later calls in ms); fn must block until done."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return first, 1e3 * float(np.median(ts))


# ----------------------------------------------------------------------------- sections

def sweep(args) -> list[dict]:
    ref = dict(n=512, layers=2, attention="probabilistic", iters=100)
    if args.grid:
        combos = list(itertools.product(args.keypoints, args.layers, args.attention, args.iterations))
    else:  # one factor at a time around the reference
        combos = {(ref["n"], ref["layers"], ref["attention"], ref["iters"])}
        combos |= {(n, ref["layers"], ref["attention"], ref["iters"]) for n in args.keypoints}
        combos |= {(ref["n"], L, a, ref["iters"]) for L in args.layers for a in args.attention}
        combos |= {(ref["n"], ref["layers"], ref["attention"], it) for it in args.iterations}
        combos = sorted(combos, key=lambda c: (c[2], c[1], c[0], c[3]))
    rows = []
    for (n, L, mode, iters), dtype in itertools.product(combos, args.compute_dtype):
        cfg = reference_config(layers=L, attention=mode, sinkhorn_iterations=iters, compute_dtype=dtype)
        params = jaxglue.init(cfg, 0)
        kpts, desc, prior = random_pair(cfg, n)
        first, ms = median_time(lambda: jaxglue.match(params, kpts, desc, prior, image_size=SIZE), args.repeats)
        row = {"keypoints": n, "layers": L, "attention": mode, "heads": cfg.heads, "sinkhorn_iterations": iters,
               "compute_dtype": dtype, "median_ms": round(ms, 2), "first_call_s": round(first, 2)}
        rows.append(row)
        print(f"  N={n:5d} L={L} {mode:13s} heads={cfg.heads} iters={iters:3d} {dtype:8s}: {ms:8.1f} ms/pair  "
              f"(first call {first:.2f} s)", flush=True)
    return rows


def gnn_flops(cfg: jaxglue.MatcherConfig, n: int, m: int) -> dict:
    """Multiply-add FLOPs (2 per MAC) of the matmuls of one forward pass."""
    D = cfg.model_dim
    per_image_step = lambda a, b: 2 * a * D * D * 3 + 2 * a * b * D * 2 + 2 * a * D * D + 2 * a * (2 * D) * (2 * D) \
        + 2 * a * (2 * D) * D  # q/k/v, logits + messages, merge, MLP 2D->2D->D
    gnn = cfg.layers * (per_image_step(n, n) + per_image_step(m, m) + per_image_step(n, m) + per_image_step(m, n))
    enc = 0
    if cfg.descriptor_dim != D:
        enc += 2 * (n + m) * cfg.descriptor_dim * D
    if cfg.keypoint_encoder:
        dims = (3, *cfg.keypoint_encoder_layers, D)
        enc += sum(2 * (n + m) * a * b for a, b in zip(dims[:-1], dims[1:]))
    final = 2 * (n + m) * D * D + 2 * n * m * D  # final projection + score matrix
    return {"gnn": gnn, "encoders": enc, "final_and_scores": final, "total": gnn + enc + final}


def matmul_rate(repeats: int, size: int = 2048, dtype: str = "float32") -> float:
    """FLOP/s of a size^3 `jnp.dot` with `dtype` inputs (float32 accumulation for bfloat16)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), (size, size), dtype)
    f = jax.jit(partial(jnp.dot, preferred_element_type=jnp.float32))
    _, ms = median_time(lambda: f(a, b).block_until_ready(), repeats)
    return 2 * size**3 / (ms / 1e3)


def breakdown(args) -> dict:
    """{"<dtype>@<N>": breakdown} for each --compute-dtype and --keypoints."""
    return {f"{dtype}@{n}": breakdown_one(args, dtype, n) for n in args.keypoints for dtype in args.compute_dtype}


def _breakdown_model(args, dtype: str) -> jaxglue.MatcherParams:
    """The model the breakdown times: --model (a shipped name or folder) or the random reference."""
    if args.model:
        return jaxglue.load(args.model, compute_dtype=dtype)
    return jaxglue.init(reference_config(compute_dtype=dtype), 0)


def step_flops(D: int, n: int, m: int) -> dict:
    """Multiply-add FLOPs of one direction of one attention step (n queries, m keys, 1 head)."""
    return {"qkv": 2 * n * D * D + 2 * 2 * m * D * D, "qk": 2 * n * m * D, "av": 2 * n * m * D,
            "merge_mlp": 2 * n * D * D + 2 * n * (2 * D) * (2 * D) + 2 * n * (2 * D) * D}


def breakdown_one(args, dtype: str, n: int) -> dict:
    """Every part of one match at N = M = n, each jitted and timed alone on device arrays.

    The parts: host-side checks and padding, host->device copy, the encoders, the prior's
    four distance matrices, each attention step (both images), inside one step of image 0 its
    q/k/v projections, q.k logits, prior bias + mask + softmax, alpha.v, merge + MLP; final
    projection + score matrix; Sinkhorn; match extraction. Each with its GEMM floor (FLOPs at
    the machine's 2048^3 matmul rate in `dtype`)."""
    import jax
    import jax.numpy as jnp

    from jaxglue.api import _match_padded, pad_pair
    from jaxglue.attention import attend, attention_logits, split_heads
    from jaxglue.model import (MLP, AttentionalStep, extract_matches, forward, normalize_for_encoder, step_priors,
                               unit_descriptors)
    from jaxglue.precision import bmm, matmul, resolve_compute_dtype
    from jaxglue.prior import assignment_log_prior, cross_sqdist, self_sqdist
    from jaxglue.sinkhorn import optimal_transport_scaling, optimal_transport_until_converged

    R = args.repeats
    params = _breakdown_model(args, dtype)
    cfg = params.config
    cdt = resolve_compute_dtype(cfg.compute_dtype)
    print(f"  compute dtype {cdt}, N = M = {n}, model {args.model or 'random reference'} "
          f"(C={cfg.descriptor_dim}, D={cfg.model_dim}, L={cfg.layers}, {cfg.sinkhorn_iterations} iterations):")
    real = tum_pair(cfg, n, args.data) if args.data else None
    if real is None:
        kpts, desc, prior = random_pair(cfg, n)
        size, what = SIZE, "random keypoints and descriptors"
    else:
        kpts, desc, prior, size = real
        what = f"{args.data.name} frames 0 -> 3, top {n} keypoints + random fill-in, depth + GT-pose prior"
    print(f"  pair: {what}")
    T = lambda fn: median_time(lambda: jax.block_until_ready(fn()), R)[1]
    rows: list[tuple[str, float, float]] = []  # (part, ms, GFLOP)
    t_match = T(lambda: jaxglue.match(params, kpts, desc, prior, image_size=size))
    fixed = jaxglue.MatcherParams(params.variables, dataclasses.replace(cfg, sinkhorn_tolerance=0.0))
    t_match_fixed = T(lambda: jaxglue.match(fixed, kpts, desc, prior, image_size=size))
    t_pad = T(lambda: pad_pair(params, kpts, desc, prior, image_size=size))
    batch, _ = pad_pair(params, kpts, desc, prior, image_size=size)
    t_put = T(lambda: jax.device_put(batch))
    dev = jax.device_put(batch)
    thr = np.float32(cfg.match_threshold)
    t_padded = T(lambda: _match_padded(params, dev, thr, np.float32(0), False))
    fwd = jax.jit(forward)
    t_fwd = T(lambda: fwd(params, dev))
    V = params.variables["params"]
    D, C = cfg.model_dim, cfg.descriptor_dim
    # in situ (inside the whole compiled forward, where XLA fuses across parts): the cost of
    # the last layer = forward - forward without it; Sinkhorn's = forward - forward with 1 iteration
    situ = {}
    if cfg.layers > 1:
        cut = dict(V)
        for i in (2 * cfg.layers - 2, 2 * cfg.layers - 1):
            cut.pop(f"layers_{i}")
        if "log_sigma" in cut:
            cut["log_sigma"] = cut["log_sigma"][:-1]
        fewer = jaxglue.MatcherParams({**params.variables, "params": cut},
                                      dataclasses.replace(cfg, layers=cfg.layers - 1))
        situ["one layer (self + cross step), in situ"] = t_fwd - T(lambda: fwd(fewer, dev))
    one_it = jaxglue.MatcherParams(params.variables, dataclasses.replace(cfg, sinkhorn_iterations=1))
    situ[f"Sinkhorn, {cfg.sinkhorn_iterations - 1} of its iterations, in situ"] = t_fwd - T(lambda: fwd(one_it, dev))
    fwd_es = jax.jit(lambda p, b: forward(p, b, early_stop=True))
    situ[f"forward with Sinkhorn stopped at tolerance {cfg.sinkhorn_tolerance:g}"] = T(lambda: fwd_es(params, dev))

    @jax.jit
    def encoders(b):
        f0, f1 = b.desc0, b.desc1
        if cfg.descriptor_norm == "l2":
            f0, f1 = unit_descriptors(f0), unit_descriptors(f1)
        if C != D:
            f0, f1 = (matmul(f, V["input_proj"]["kernel"], cdt) + V["input_proj"]["bias"] for f in (f0, f1))
        kenc = MLP((*cfg.keypoint_encoder_layers, D), cfg.mlp_norm, cdt)
        for k, f in ((b.kpts0, f0), (b.kpts1, f1)):
            x = jnp.concatenate([normalize_for_encoder(k, b.size0), jnp.ones_like(k[..., :1])], -1)
            f = f + kenc.apply({"params": V["kenc"]}, x)
        return f0, f1

    enc_fl = 2 * 2 * n * C * D * (C != D)
    dims = (3, *cfg.keypoint_encoder_layers, D)
    enc_fl += sum(2 * 2 * n * a * b for a, b in zip(dims[:-1], dims[1:]))
    rows.append(("encoders (unit descriptors, input projection, keypoint MLP)", T(lambda: encoders(dev)), enc_fl))

    @jax.jit
    def distances(b):
        pr = b.prior
        vA, vB = pr.valid_A & b.mask0, pr.valid_B & b.mask1
        return (self_sqdist(b.kpts0, b.size0), self_sqdist(b.kpts1, b.size1),
                cross_sqdist(pr.pred_AB, vA, b.kpts1, b.size1, pr.metric_AB),
                cross_sqdist(pr.pred_BA, vB, b.kpts0, b.size0, pr.metric_BA))

    rows.append(("prior: 4 distance matrices [N, N]", T(lambda: distances(dev)), 0))
    d2s = distances(dev)
    vA, vB = dev.prior.valid_A & dev.mask0, dev.prior.valid_B & dev.mask1
    f0, f1 = encoders(dev)
    sig = jnp.exp(V["log_sigma"]) if "log_sigma" in V else jnp.full((cfg.layers, 2), 0.1)
    sf = step_flops(D, n, n)

    for i in range(2 * cfg.layers):
        cross = bool(i % 2)
        # the step computes its own distances (in row chunks for large N), as inside the model
        step = jax.jit(lambda a, b, s: AttentionalStep(cfg).apply({"params": V[f"layers_{i}"]}, a, b, dev.mask0,
                                                                      dev.mask1, cross, sigma=s,
                                                                      **step_priors(dev)[cross]))
        rows.append((f"attention step {i} ({'cross' if cross else 'self'}, both images, its prior distances)",
                     T(lambda: step(f0, f1, sig[i // 2, i % 2])), 2 * sum(sf.values())))
        f0, f1 = step(f0, f1, sig[i // 2, i % 2])

    # inside one cross step of image 0 (the parts the whole step fuses)
    P = V["layers_1"]
    proj = lambda f, name: matmul(f, P[name]["kernel"], cdt) + P[name]["bias"]
    qkv = jax.jit(lambda a, b: tuple(split_heads(proj(x, nm), cfg.heads) for x, nm in ((a, "q"), (b, "k"), (b, "v"))))
    q, k, v = qkv(f0, f1)
    qk = jax.jit(lambda q, k: bmm(q, k, cdt, transpose_b=True))
    lg = qk(q, k)
    soft = jax.jit(lambda lg, d2, vd, s: jax.nn.softmax(jnp.where(dev.mask1[:, None, None, :], lg / 16.0 - jnp.where(
        vd[..., None], jnp.clip(d2 / s, 0, 1e4), 0)[:, None], -jnp.inf), -1))
    alpha = soft(lg, d2s[2], vA, sig[0, 1])
    av = jax.jit(lambda a, v: bmm(a, v, cdt))
    msg = av(alpha, v)[:, 0]
    mlp = MLP((2 * D, D), cfg.mlp_norm, cdt)
    merge_mlp = jax.jit(lambda f, m: f + mlp.apply({"params": P["mlp"]}, jnp.concatenate([f, proj(m, "merge")], -1)))
    logits_all = jax.jit(lambda q, k, d2, vd, s: attention_logits(q, k, cfg.attention, d2, vd, s, cdt))
    whole = jax.jit(lambda q, k, v, d2, vd, s: attend(q, k, v, dev.mask1, cfg.attention, d2, vd, s, cdt)[0])
    inner = [("  q/k/v projections", T(lambda: qkv(f0, f1)), sf["qkv"]),
             ("  q.k logits [N, N]", T(lambda: qk(q, k)), sf["qk"]),
             ("  prior bias + mask + softmax", T(lambda: soft(lg, d2s[2], vA, sig[0, 1])), 0),
             ("  alpha.v", T(lambda: av(alpha, v)), sf["av"]),
             ("  merge + MLP", T(lambda: merge_mlp(f0, msg)), sf["merge_mlp"]),
             ("  attend() as one jit (logits to messages)", T(lambda: whole(q, k, v, d2s[2], vA, sig[0, 1])),
              sf["qk"] + sf["av"]),
             ("  attention_logits() alone", T(lambda: logits_all(q, k, d2s[2], vA, sig[0, 1])), sf["qk"])]

    @jax.jit
    def scores_fn(a, b):
        W, bias = V["final_proj"]["kernel"], V["final_proj"]["bias"]
        m0, m1 = a @ W + bias, b @ W + bias
        return jnp.einsum("bnd,bmd->bnm", m0, m1) / jnp.sqrt(jnp.float32(D))

    rows.append(("final projection + score matrix (float32)", T(lambda: scores_fn(f0, f1)), 2 * 2 * n * D * D + 2 * n * n * D))
    S = scores_fn(f0, f1)
    if cfg.assignment_prior:
        w_ap, nu_ap = jnp.exp(V["log_assignment_prior"])
        ap = jax.jit(lambda S: S + assignment_log_prior(d2s[2], vA, d2s[3], vB, w_ap, nu_ap))
        rows.append(("assignment prior (score bias) [N, N]", T(lambda: ap(S)), 0))
        S = ap(S)
    ot = jax.jit(optimal_transport_scaling, static_argnums=2)
    bin_score = V["bin_score"]
    rows.append((f"Sinkhorn, {cfg.sinkhorn_iterations} iterations (scaling domain)",
                 T(lambda: ot(S, bin_score, cfg.sinkhorn_iterations, dev.mask0, dev.mask1)), 0))
    if cfg.sinkhorn_tolerance > 0:
        until = jax.jit(optimal_transport_until_converged, static_argnums=(2, 3))
        its = int(until(S, bin_score, cfg.sinkhorn_iterations, cfg.sinkhorn_tolerance, dev.mask0, dev.mask1)[1][0])
        rows.append((f"Sinkhorn to tolerance {cfg.sinkhorn_tolerance:g} ({its} iterations on these scores)",
                     T(lambda: until(S, bin_score, cfg.sinkhorn_iterations, cfg.sinkhorn_tolerance, dev.mask0,
                                     dev.mask1)), 0))
    log_P = fwd(params, dev)
    ext = jax.jit(extract_matches)
    rows.append(("match extraction", T(lambda: ext(log_P, dev.mask0, dev.mask1, thr)), 0))
    rate = matmul_rate(R, dtype=cdt)
    out = {"keypoints": n, "pair": what, "compute_dtype": cdt, "model": args.model or "reference", "match_ms": t_match,
           "match_fixed_iterations_ms": t_match_fixed,
           "checks_and_padding_ms": t_pad, "host_to_device_ms": t_put, "device_forward_and_extract_ms": t_padded,
           "forward_ms": t_fwd, "matmul_gflops": rate / 1e9, "in_situ_ms": situ,
           "parts": [{"part": p, "ms": ms, "gflop": fl / 1e9, "floor_ms": 1e3 * fl / rate} for p, ms, fl in rows],
           "inside_one_cross_step_image0": [{"part": p.strip(), "ms": ms, "gflop": fl / 1e9, "floor_ms": 1e3 * fl / rate}
                                            for p, ms, fl in inner]}
    out["parts_sum_ms"] = sum(r["ms"] for r in out["parts"])
    print(f"  {'jaxglue.match end to end':60s} {t_match:8.2f} ms")
    print(f"  {'jaxglue.match, sinkhorn_tolerance=0 (fixed iterations)':60s} {t_match_fixed:8.2f} ms")
    print(f"  {'host-side checks + padding (pad_pair)':60s} {t_pad:8.2f} ms")
    print(f"  {'host -> device copy':60s} {t_put:8.2f} ms")
    print(f"  {'compiled forward + extraction (device arrays)':60s} {t_padded:8.2f} ms")
    print(f"  {'of which forward (log P), fixed iterations':60s} {t_fwd:8.2f} ms")
    for k, v in situ.items():
        print(f"  {k:60s} {v:8.2f} ms")
    for r in out["parts"] + [{"part": "inside one cross step, image 0 only:", "ms": float("nan"), "gflop": 0,
                              "floor_ms": 0}] + out["inside_one_cross_step_image0"]:
        fl = f"  {r['gflop']:6.2f} GFLOP, floor {r['floor_ms']:6.2f} ms" if r["gflop"] else ""
        print(f"  {r['part']:60s} {r['ms']:8.2f} ms{fl}")
    print(f"  sum of the parts {out['parts_sum_ms']:.1f} ms vs forward + extraction {t_padded:.1f} ms; "
          f"{cdt} matmul rate {rate / 1e9:.0f} GFLOP/s (2048^3 jnp.dot)", flush=True)
    return out


def batch_throughput(args) -> list[dict]:
    rows = []
    for dtype in args.compute_dtype:
        cfg = reference_config(compute_dtype=dtype)
        rows += batch_throughput_one(args, jaxglue.init(cfg, 0))
    return rows


def batch_throughput_one(args, params) -> list[dict]:
    import jax

    from jaxglue.api import pad_pair

    dtype = params.config.compute_dtype
    kpts, desc, prior = random_pair(params.config, 512)
    _, single = median_time(lambda: jaxglue.match(params, kpts, desc, prior, image_size=SIZE), args.repeats)
    one, _ = pad_pair(params, kpts, desc, prior, image_size=SIZE)
    rows = []
    for B in (1, 4, 8, 16):
        batch = jax.tree.map(lambda x: np.repeat(x, B, 0), one)
        run = lambda: jax.block_until_ready(jaxglue.match_batch(params, batch).matches0)
        first, ms = median_time(run, max(3, args.repeats // 2))
        rows.append({"batch": B, "compute_dtype": dtype, "ms_per_call": ms, "pairs_per_s": B / (ms / 1e3),
                     "speedup_vs_single_calls": B * single / ms, "first_call_s": first})
        print(f"  {dtype:8s} B={B:2d}: {ms:8.1f} ms/call, {B / (ms / 1e3):6.1f} pairs/s, "
              f"{B * single / ms:.2f}x the throughput of {B} single calls ({single:.1f} ms each)", flush=True)
    return rows


def train_step(args) -> list[dict]:
    return [train_step_one(args, dtype) for dtype in args.compute_dtype]


def train_step_one(args, dtype: str) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxglue.data.pairs import TrainingBatch
    from jaxglue.model import MatcherConfig, PairBatch, init_variables
    from jaxglue.prior import stack_priors
    from jaxglue.training import TrainConfig, TrainState, make_optimizer, make_train_step

    B, n = 8, 512
    mcfg = MatcherConfig(compute_dtype=dtype)  # training default: SIFT 128-d, D = 256, L = 2
    tcfg = TrainConfig(batch_size=B)
    rng = np.random.default_rng(0)
    k0 = rng.uniform([0, 0], [639, 479], (B, n, 2)).astype(np.float32)
    k1 = np.clip(k0 + rng.normal(0, 2, k0.shape), 0, 479).astype(np.float32)
    d = rng.normal(size=(B, n, 128)).astype(np.float32)
    prior = stack_priors([jaxglue.prior_from_homography(a, b, np.eye(3), SIZE, SIZE) for a, b in zip(k0, k1)])
    ones, mask = np.ones((B, n), np.float32), np.ones((B, n), bool)
    size = np.tile(np.array(SIZE, np.float32), (B, 1))
    pairs = PairBatch(k0, k1, d, d + 0.1, ones, ones, mask, mask, size, size, prior)
    gt = np.tile(np.arange(n, dtype=np.int32), (B, 1))
    dist = np.full((B, n, n), np.inf, np.float32)
    dist[:, np.arange(n), np.arange(n)] = 1.0
    batch = jax.device_put(TrainingBatch(pairs, gt, gt, dist))
    tx = make_optimizer(tcfg)
    v = init_variables(mcfg, jax.random.PRNGKey(0))
    state = {"s": TrainState(v, tx.init(v), jnp.zeros((), jnp.int32))}
    step = make_train_step(mcfg, tcfg, tx)

    def run():
        state["s"], loss = step(state["s"], batch)
        loss.block_until_ready()

    first, ms = median_time(run, max(3, args.repeats // 3))
    out = {"batch": B, "keypoints": n, "layers": mcfg.layers, "compute_dtype": dtype, "step_ms": ms, "pairs_per_s": B / (ms / 1e3),
           "compile_s": first}
    print(f"  train step N={n} L={mcfg.layers} B={B} {dtype}: {ms:.0f} ms = {out['pairs_per_s']:.1f} pairs/s "
          f"(first call {first:.1f} s)", flush=True)
    return out


def compile_counts(args) -> dict:
    from jaxglue.api import _match_padded, bucket_size

    cfg = reference_config(sinkhorn_iterations=20)
    params = jaxglue.init(cfg, 0)
    counts = (100, 200, 250, 300, 400, 500, 512, 600, 700, 1000, 1024, 300, 100)
    before = _match_padded._cache_size()
    for n in counts:
        kpts, desc, prior = random_pair(cfg, n, seed=n)
        jaxglue.match(params, kpts, desc, prior, image_size=SIZE)
    compiled = _match_padded._cache_size() - before
    buckets = len({bucket_size(n) for n in counts})
    print(f"  {len(counts)} calls with keypoint counts {counts}: {compiled} compilations, "
          f"{buckets} distinct buckets", flush=True)
    return {"counts": counts, "compilations": compiled, "buckets": buckets}


MEMORY_CHILD = """
import json, resource, numpy as np, jax, jaxglue, sys
sys.path.insert(0, {here!r})
from match_speed import SIZE, random_pair, reference_config
from jaxglue.api import _match_padded, pad_pair
cfg = reference_config()
params = jaxglue.init(cfg, 0)
kpts, desc, prior = random_pair(cfg, 2048)
batch, _ = pad_pair(params, kpts, desc, prior, image_size=SIZE)
compiled = _match_padded.lower(params, batch, np.float32(0), np.float32(0), False).compile()
ma = compiled.memory_analysis()
jaxglue.match(params, kpts, desc, prior, image_size=SIZE)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({{"keypoints": 2048, "xla_temp_mb": ma.temp_size_in_bytes / 2**20,
                  "xla_argument_mb": ma.argument_size_in_bytes / 2**20,
                  "xla_output_mb": ma.output_size_in_bytes / 2**20, "peak_rss_mb": peak}}))
"""


def memory(args) -> dict:
    here = os.path.dirname(os.path.abspath(__file__))
    r = subprocess.run([sys.executable, "-c", MEMORY_CHILD.format(here=here)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"  N=2048: XLA temporaries {out['xla_temp_mb']:.0f} MB, arguments {out['xla_argument_mb']:.0f} MB, "
          f"peak RSS of the process {out['peak_rss_mb']:.0f} MB", flush=True)
    return out


def sparse_step(q, k, v, idx, bias):
    """Top-k attention: q [N, d]; k, v [M, d]; idx [N, K] key indices; bias [N, K] the
    prior's log-weights -d2/sigma of those keys. -> messages [N, d]."""
    import jax
    import jax.numpy as jnp

    kg, vg = k[idx], v[idx]                                   # [N, K, d]
    logits = jnp.einsum("nd,nkd->nk", q, kg) / jnp.sqrt(q.shape[-1]) + bias
    return jnp.einsum("nk,nkd->nd", jax.nn.softmax(logits, -1), vg)


def sparse(args) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from jaxglue.attention import attend
    from jaxglue.model import sigmas
    from jaxglue.prior import cross_sqdist

    sigma = float(sigmas(jaxglue.load("pretrained"))[0, 1])  # first cross step of the shipped model
    D, rows = 256, []
    for n in [n for n in args.keypoints if n >= 1024] or [1024, 2048]:
        rng = np.random.default_rng(0)
        kB = rng.uniform((0, 0), (640, 480), (n, 2)).astype(np.float32)
        pred = (kB[rng.permutation(n)] + rng.normal(0, 3, (n, 2))).astype(np.float32)
        size = jnp.array([SIZE], jnp.float32)
        d2 = cross_sqdist(pred[None], jnp.ones((1, n), bool), kB[None], size)       # [1, N, M]
        q, k, v = (jnp.asarray(rng.normal(size=(1, 1, n, D)), jnp.float32) for _ in range(3))
        valid, mask = jnp.ones((1, n), bool), jnp.ones((1, n), bool)
        dense = jax.jit(lambda q, k, v, d2: attend(q, k, v, mask, "probabilistic", d2, valid, sigma)[0])
        _, t_dense = median_time(lambda: dense(q, k, v, d2).block_until_ready(), args.repeats)
        prior_w = np.asarray(jax.nn.softmax(-d2[0] / sigma, -1))
        for K in (32, 64, 128):
            select = jax.jit(lambda d2, K=K: jax.lax.top_k(-d2[0], K))
            _, t_select = median_time(lambda: jax.block_until_ready(select(d2)), args.repeats)
            neg, idx = select(d2)
            step = jax.jit(sparse_step)
            _, t_step = median_time(lambda: step(q[0, 0], k[0, 0], v[0, 0], idx, neg / sigma).block_until_ready(),
                                    args.repeats)
            dropped = 1.0 - np.take_along_axis(prior_w, np.asarray(idx), 1).sum(1)
            row = {"keypoints": n, "k": K, "dense_step_ms": t_dense, "topk_select_ms": t_select,
                   "sparse_step_ms": t_step, "sparse_total_ms": t_select + t_step,
                   "prior_weight_outside_topk_median": float(np.median(dropped)),
                   "prior_weight_outside_topk_p90": float(np.quantile(dropped, 0.9)), "sigma": sigma}
            rows.append(row)
            print(f"  N={n:5d} k={K:4d}: dense step {t_dense:7.1f} ms | top-k select {t_select:6.1f} + sparse "
                  f"step {t_step:6.1f} = {t_select + t_step:6.1f} ms | prior weight outside top-k: median "
                  f"{row['prior_weight_outside_topk_median']:.1e}, p90 {row['prior_weight_outside_topk_p90']:.1e}",
                  flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--keypoints", type=int, nargs="+", default=[256, 512, 1024, 2048])
    ap.add_argument("--layers", type=int, nargs="+", default=[1, 2, 3, 9])
    ap.add_argument("--attention", nargs="+", default=["probabilistic", "none"])
    ap.add_argument("--iterations", type=int, nargs="+", default=[20, 50, 100])
    ap.add_argument("--compute-dtype", nargs="+", choices=jaxglue.precision.COMPUTE_DTYPES,
                    default=list(jaxglue.precision.COMPUTE_DTYPES),
                    help="matrix-product dtypes to measure (sweep, breakdown, batch, train)")
    ap.add_argument("--grid", action="store_true", help="sweep the full grid instead of one factor at a time")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_rpy",
                    help="breakdown: a TUM-format sequence for a real pair (frames 0 -> 3); '' or missing = random inputs")
    ap.add_argument("--model", default="pretrained",
                    help="breakdown: a shipped model name or model folder ('' = the random D=256 reference config)")
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args()
    import jax

    meta = {"machine": platform.platform(), "processor": jaxglue.precision.cpu_info().describe(), "cpus": os.cpu_count(),
            "jax": jax.__version__, "jaxglue": jaxglue.__version__, "repeats": args.repeats,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    results: dict = {"meta": meta}
    fns = {"sweep": sweep, "breakdown": breakdown, "batch": batch_throughput, "train": train_step,
           "compile": compile_counts, "memory": memory, "sparse": sparse}
    for name in SECTIONS:
        if name in args.only:
            print(f"[{name}]", flush=True)
            results[name] = fns[name](args)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
        print(f"written {args.out}")


if __name__ == "__main__":
    main()
