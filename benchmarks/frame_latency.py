"""What one SLAM frame costs end to end: features + prior + match, with each part's share.

    python benchmarks/frame_latency.py [--data ../shared/data/tum_fr1_rpy] [--keypoints 512]
                                       [--gap 3] [--repeats 15] [--compute-dtype auto]

A front end keeps the previous frame A's keypoints; for each new frame B it runs:

1. ``features``: ``jaxglue.features.extract(image_B)`` (OpenCV SIFT or ORB as the model's
   descriptors need, ``--extractor``; top N after the NMS the model was trained with,
   ``--nms-radius``; raw SIFT also as before 2026-12-24, every detection described) on the
   640x480 image (already decoded and undistorted: loading is timed apart as ``load``);
2. ``prior``: ``jaxglue.prior_from_depth(kpts_A, kpts_B, depth_A, depth_B, K, K, T_AB)`` with
   T_AB from the motion estimate (here the GT pose of the TUM sample) -- eagerly, as users call
   it, and under ``jax.jit`` (``prior (jit)``), which shows the cost of eager dispatch;
3. ``match``: ``jaxglue.match(params, ...)`` with the shipped model (NumPy in, matches out).

Every part is timed alone (median of ``--repeats`` after a warm-up), interleaved, and the frame
as one sequence (``frame``: features + eager prior + match). CPU and its bf16 support are
printed; compare numbers only within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from export_speed import cpu_bf16, cpu_name  # noqa: E402

import jaxglue  # noqa: E402
from jaxglue.checkpoint import training_data_config  # noqa: E402
from jaxglue.data.tum_format import read_tum_sequence  # noqa: E402
from jaxglue.features import DESCRIPTOR_DIM, EXTRACTORS, FeatureConfig, extract, nms  # noqa: E402
from jaxglue.geometry import relative_pose_from_world  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_rpy"


def _trained_nms_radius(ckpt: str) -> float:
    """The NMS radius (px) of the model's training features, as its saved config records; 4 (the
    FeatureConfig default) where it records none."""
    return float(training_data_config(ckpt).get("nms_radius", FeatureConfig.nms_radius))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    shared = Path(os.environ.get("JAXGLUE_SHARED_DATA") or DEFAULT_DATA.parent)
    p.add_argument("--data", type=Path, default=shared / "tum_fr1_rpy",
                   help="a TUM-format sequence folder (default: the shared TUM sample)")
    p.add_argument("--ckpt", default="pretrained")
    p.add_argument("--keypoints", type=int, default=512)
    p.add_argument("--extractor", choices=EXTRACTORS,
                   help="features of the frames (default: the one whose descriptor size the model takes: "
                        "sift for sift-prior-l2, orb for orb-prior-l2)")
    p.add_argument("--nms-radius", type=float, default=None,
                   help="px (0 = the detector's raw top-N); default: what the model was trained with (0 for "
                        "pretrained, 4 for sift-prior-l2)")
    p.add_argument("--gap", type=int, default=3, help="frames between A and B")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--compute-dtype", default="auto", choices=jaxglue.precision.CONFIG_DTYPES,
                   help="auto = what jaxglue.load gives a user: bf16 where the CPU has bf16 units")
    p.add_argument("--no-tune-allocator", action="store_true",
                   help="keep glibc's default allocator (jaxglue.tune_allocator() is called otherwise, as the "
                        "tracker does)")
    p.add_argument("--out", help="write the results as JSON")
    a = p.parse_args()
    allocator = (jaxglue.runtime.allocator_settings() if a.no_tune_allocator else jaxglue.tune_allocator()).describe()
    if not (a.data / "associated.txt").is_file() and not (a.data / "rgb.txt").is_file():
        p.error(f"--data: {a.data} is not a TUM-format sequence (no associated.txt / rgb.txt)")

    seq = read_tum_sequence(a.data)
    params = jaxglue.load(a.ckpt).with_compute_dtype(a.compute_dtype)
    extractor = a.extractor or next(e for e, c in DESCRIPTOR_DIM.items() if c == params.config.descriptor_dim)
    nms_radius = a.nms_radius if a.nms_radius is not None else _trained_nms_radius(a.ckpt)
    fcfg = FeatureConfig(extractor=extractor, max_keypoints=a.keypoints, nms_radius=nms_radius)
    iA, iB = 0, a.gap
    size = seq.image_size
    img_A, img_B = seq.image(iA), seq.image(iB)
    dep_A, dep_B = seq.depth(iA), seq.depth(iB)
    T_AB = relative_pose_from_world(seq.frames[iA].pose, seq.frames[iB].pose)
    fA = extract(img_A, fcfg)
    K = seq.K

    prior_jit = jax.jit(jaxglue.prior_from_depth, static_argnames=("size_A", "size_B", "depth_mode"))

    def features():
        return extract(img_B, fcfg)

    fB = features()

    def prior():
        return jaxglue.prior_from_depth(fA.kpts, fB.kpts, dep_A, dep_B, K, K, T_AB)

    def prior_jitted():
        return jax.block_until_ready(prior_jit(fA.kpts, fB.kpts, dep_A, dep_B, K, K, T_AB, size_A=size, size_B=size))

    pr = prior()

    def match():
        return jaxglue.match(params, (fA.kpts, fB.kpts), (fA.desc, fB.desc), pr, image_size=size)

    def frame():
        f = extract(img_B, fcfg)
        q = jaxglue.prior_from_depth(fA.kpts, f.kpts, dep_A, dep_B, K, K, T_AB)
        return jaxglue.match(params, (fA.kpts, f.kpts), (fA.desc, f.desc), q, image_size=size)

    def load():
        return seq.image(iB), seq.depth(iB)

    def features_all_described():
        # raw SIFT top-N as extract() did before 2026-12-24: every detection described, then the top N
        kps, desc = cv2.SIFT_create().detectAndCompute(img_B, None)
        keep = nms(np.array([k.pt for k in kps], np.float32).reshape(-1, 2),
                   np.array([k.response for k in kps], np.float32), 0.0, a.keypoints)
        return [kps[i] for i in keep], desc[keep]

    parts = {"load": load, "features": features, "prior": prior, "prior (jit)": prior_jitted,
             "match": match, "frame": frame}
    if extractor == "sift" and nms_radius <= 0:
        parts["features, every detection described"] = features_all_described
    first = {}
    for k, f in parts.items():  # warm-up; the first call includes compilation
        t = time.perf_counter()
        f()
        first[k] = time.perf_counter() - t
    times = {k: [] for k in parts}
    for _ in range(a.repeats):
        for k, f in parts.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    n_matches = int((match().matches0 >= 0).sum())
    print(f"CPU: {cpu_name()} ({cpu_bf16()}), {os.cpu_count()} cores; jax {jax.__version__}; "
          f"{a.data.name} frames {iA} -> {iB}, {size[1]}x{size[0]}, {len(fA.kpts)} / {len(fB.kpts)} {extractor} keypoints "
          f"(NMS {nms_radius:g} px), "
          f"{a.ckpt} (L={params.config.layers}, Sinkhorn: at most {params.config.sinkhorn_iterations} iterations, stopped at tolerance {params.config.sinkhorn_tolerance:g}, "
          f"{jaxglue.precision.describe_compute_dtype(a.compute_dtype)}), {n_matches} matches; median of {a.repeats}, interleaved; {allocator}")
    total = ms["features"] + ms["prior"] + ms["match"]
    for k in parts:
        share = f"{100 * ms[k] / total:5.1f} % of features + prior + match" if k in ("features", "prior", "match") else ""
        print(f"  {k:36s} {ms[k]:8.1f} ms   (first call {1e3 * first[k]:7.0f} ms)  {share}")
    print(f"  sum of parts {total:8.1f} ms; with the jitted prior {total - ms['prior'] + ms['prior (jit)']:.1f} ms")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"cpu": cpu_name(), "cpu_flags": cpu_bf16(), "allocator": allocator, "ms": ms, "first_call_s": first,
                       "keypoints": [len(fA.kpts), len(fB.kpts)], "extractor": extractor, "nms_radius": nms_radius,
                       "matches": n_matches,
                       "compute_dtype": a.compute_dtype,
                       "compute_dtype_used": jaxglue.precision.resolve_compute_dtype(a.compute_dtype)}, f, indent=2)


if __name__ == "__main__":
    main()
