"""onnxruntime (CPU) vs JAX, ms per pair, for the exported matcher, in the same run.

    python benchmarks/export_speed.py [--ckpt pretrained] [--keypoints 512 1024] [--repeats 15]

For each bucket N: the shipped model exported to ONNX (``jaxglue.export.to_onnx``, Sinkhorn
unrolled by EXPORT_UNROLL, and with ``--compare-unroll`` also with a plain loop) run by
onnxruntime, and the same program under ``jax.jit`` and as ``jaxglue.match`` (NumPy in,
matches out), timed interleaved on one random pair of N keypoints per image with a prior.
Medians after one warm-up call each; conversion, session creation and compile times are
reported separately. Prints a table and writes JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import numpy as np

import jaxglue
from jaxglue import export as ex


def cpu_name() -> str:
    return jaxglue.precision.cpu_info().name


def cpu_bf16() -> str:
    """The CPU's bf16-relevant flags, comma-separated ("none" without any)."""
    flags = jaxglue.precision.cpu_info().flags
    return ",".join(f for f in ("amx_bf16", "avx512_bf16", "avx512f") if f in flags) or "none"


def random_pair(n: int, C: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    size = (480, 640)
    kA = rng.uniform((0, 0), (639, 479), (n, 2)).astype(np.float32)
    kB = (kA + rng.normal(0, 2, (n, 2))).clip((0, 0), (639, 479)).astype(np.float32)
    dA = rng.normal(size=(n, C)).astype(np.float32)
    dB = (dA + 0.4 * rng.normal(size=(n, C))).astype(np.float32)
    dA /= np.linalg.norm(dA, axis=1, keepdims=True)
    dB /= np.linalg.norm(dB, axis=1, keepdims=True)
    prior = jaxglue.prior_from_warps(kA, kB, kA + 3, np.ones(n, bool), kB - 3, np.ones(n, bool), size, size)
    return (kA, kB), (dA, dB), prior, size


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="pretrained")
    p.add_argument("--keypoints", nargs="+", type=int, default=[512, 1024])
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0 = its default)")
    p.add_argument("--spin", action="store_true", help="let onnxruntime's idle threads spin (its default)")
    p.add_argument("--compare-unroll", action="store_true", help="also time the ONNX file with a plain loop")
    p.add_argument("--out", help="write the results as JSON")
    a = p.parse_args()
    import onnxruntime as ort

    params = jaxglue.load(a.ckpt).with_compute_dtype("float32")
    print(f"CPU: {cpu_name()} ({cpu_bf16()}), {jax.device_count()} JAX device(s), onnxruntime {ort.__version__}, "
          f"jax {jax.__version__}; model {a.ckpt}: L={params.config.layers}, D={params.config.model_dim}, "
          f"{params.config.sinkhorn_iterations} Sinkhorn iterations")
    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = a.threads
    if not a.spin:  # idle onnxruntime threads spin by default and slow the JAX calls interleaved with them
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    results = []
    for n in a.keypoints:
        kpts, desc, prior, size = random_pair(n, params.config.descriptor_dim)
        feeds = ex.feeds(params, n, kpts, desc, prior, size)
        args = [feeds[s.name] for s in ex.input_specs(params, n)]
        runners, setup = {}, {}
        variants = {"onnxruntime": ex.EXPORT_UNROLL}
        if a.compare_unroll:
            variants["onnxruntime, plain loop"] = 1
        for name, unroll in variants.items():
            t = time.perf_counter()
            model = ex.to_onnx(params, n, unroll=unroll)
            t_conv = time.perf_counter() - t
            t = time.perf_counter()
            sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
            setup[name] = {"convert_s": t_conv, "session_s": time.perf_counter() - t}
            runners[name] = lambda sess=sess: sess.run(None, feeds)
        jfn = jax.jit(ex.matcher_function(params))
        t = time.perf_counter()
        jax.block_until_ready(jfn(*args))
        setup["jax.jit (exported function)"] = {"compile_s": time.perf_counter() - t}
        runners["jax.jit (exported function)"] = lambda: jax.block_until_ready(jfn(*args))
        t = time.perf_counter()
        jaxglue.match(params, kpts, desc, prior, image_size=size)
        setup["jaxglue.match"] = {"compile_s": time.perf_counter() - t}
        runners["jaxglue.match"] = lambda: jaxglue.match(params, kpts, desc, prior, image_size=size)
        for r in runners.values():  # warm-up
            r()
        times = {k: [] for k in runners}
        for _ in range(a.repeats):  # interleaved
            for k, r in runners.items():
                times[k].append(timed(r))
        row = {"keypoints": n, "ms": {k: 1e3 * statistics.median(v) for k, v in times.items()},
               "ms_min": {k: 1e3 * min(v) for k, v in times.items()}, "setup": setup}
        results.append(row)
        base = row["ms"]["jaxglue.match"]
        print(f"\nN = {n} (median of {a.repeats}, interleaved)")
        for k, ms in row["ms"].items():
            extra = ", ".join(f"{s} {v:.1f} s" for s, v in setup[k].items())
            print(f"  {k:32s} {ms:8.1f} ms  ({ms / base:.2f}x jaxglue.match; {extra})")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"cpu": cpu_name(), "cpu_flags": cpu_bf16(), "onnxruntime": ort.__version__,
                       "jax": jax.__version__, "ckpt": a.ckpt, "results": results}, f, indent=2)


if __name__ == "__main__":
    main()
