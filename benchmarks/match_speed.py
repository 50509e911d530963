"""Time ``jaxglue.match`` end to end (NumPy in, matches out) on this machine.

    python benchmarks/match_speed.py --keypoints 512 --layers 2 9 --repeats 20

Reports, per configuration: compile time of the first call (separately), then the median and
the 10th/90th percentiles of the wall time over `--repeats` calls after warm-up. Random
keypoints/descriptors: the cost does not depend on their values. Writes JSON with --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

import jaxglue


def time_config(cfg: jaxglue.MatcherConfig, n: int, repeats: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    size = (480, 640)
    params = jaxglue.init(cfg, seed)
    kA = rng.uniform([0, 0], [639, 479], (n, 2))
    kB = np.clip(kA + rng.normal(0, 3, (n, 2)), 0, 479)
    dA = rng.normal(size=(n, cfg.descriptor_dim)).astype(np.float32)
    dB = dA + 0.3 * rng.normal(size=dA.shape).astype(np.float32)
    prior = None
    if cfg.uses_prior:
        prior = jaxglue.prior_from_homography(kA, kB, np.eye(3), size, size)
    t0 = time.perf_counter()
    jaxglue.match(params, (kA, kB), (dA, dB), prior, image_size=size)
    first = time.perf_counter() - t0
    for _ in range(2):  # warm-up
        jaxglue.match(params, (kA, kB), (dA, dB), prior, image_size=size)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jaxglue.match(params, (kA, kB), (dA, dB), prior, image_size=size)
        ts.append(time.perf_counter() - t)
    ms = 1e3 * np.array(ts)
    return {"keypoints": n, "layers": cfg.layers, "heads": cfg.heads, "attention": cfg.attention,
            "model_dim": cfg.model_dim, "descriptor_dim": cfg.descriptor_dim,
            "sinkhorn_iterations": cfg.sinkhorn_iterations,
            "first_call_s": round(first, 3), "compile_s_approx": round(first - np.median(ts), 3),
            "median_ms": round(float(np.median(ms)), 2), "p10_ms": round(float(np.percentile(ms, 10)), 2),
            "p90_ms": round(float(np.percentile(ms, 90)), 2), "repeats": repeats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keypoints", type=int, nargs="+", default=[512])
    ap.add_argument("--layers", type=int, nargs="+", default=[2, 9])
    ap.add_argument("--attention", nargs="+", default=["probabilistic", "none"])
    ap.add_argument("--sinkhorn-iterations", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", help="write results as JSON here")
    args = ap.parse_args()
    rows = []
    for n in args.keypoints:
        for L in args.layers:
            for mode in args.attention:
                cfg = jaxglue.MatcherConfig(descriptor_dim=256, model_dim=256, layers=L,
                                            heads=1 if mode != "none" else 4, attention=mode,
                                            sinkhorn_iterations=args.sinkhorn_iterations)
                r = time_config(cfg, n, args.repeats)
                rows.append(r)
                print(f"N={n:5d} L={L} {mode:13s} heads={r['heads']} D=256 iters={cfg.sinkhorn_iterations}: "
                      f"median {r['median_ms']:7.1f} ms  (p10 {r['p10_ms']:.1f}, p90 {r['p90_ms']:.1f}; "
                      f"first call {r['first_call_s']:.2f} s)", flush=True)
    if args.out:
        meta = {"machine": platform.platform(), "cpus": os.cpu_count(), "jax": __import__("jax").__version__}
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
