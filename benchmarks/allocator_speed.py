"""What ``jaxglue.tune_allocator()`` buys: SIFT extraction and ``jaxglue.match`` with glibc's
default allocator and with the tuned one, each in its own process (the setting is
process-wide), the processes alternating.

    python benchmarks/allocator_speed.py --rounds 3
    python benchmarks/allocator_speed.py --data ../shared/data/tum_fr1_rpy_full --keypoints 512 2048

Per process: a front end's loop over 10 frames of the sequence, ``--repeats`` times: each frame
extracted (``jaxglue.features.extract``, raw SIFT top-512) and matched against the previous one
(``jaxglue.match``, no prior, ``pad_to=512``); then ``jaxglue.match`` of one pair at each N of
``--keypoints`` (its keypoints tiled up to N, so N = 2048 is timed on real descriptors). Medians
after a warm-up call, with the minor page faults per call (``getrusage``). Also ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` (glibc >= 2.35:
transparent huge pages for malloc's mappings; an environment variable, so it is a third kind of
process) with ``--hugetlb``. Not a test: run it by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "tum_fr1_rpy_full"


def child(data: str, keypoints: list[int], tuned: bool, repeats: int, arenas: int | None = None) -> dict:
    import resource
    import time

    import numpy as np

    import jaxglue
    from jaxglue.data.tum_format import read_tum
    from jaxglue.features import FeatureConfig, extract

    settings = (jaxglue.tune_allocator(arenas=arenas) if tuned else jaxglue.runtime.allocator_settings())
    seq = read_tum(Path(data))[0]
    images = [seq.image(k) for k in range(0, min(len(seq), 200), 20)][:10]
    cfg = FeatureConfig(nms_radius=0)

    def timed(fn, reps):
        ts, f0 = [], resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return 1e3 * float(np.median(ts)), (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / reps

    # a front end's loop: each new frame is extracted, then matched against the previous one
    out = {"tuned": tuned, "allocator": settings.describe()}
    params = jaxglue.load("pretrained")
    H, W = images[0].shape[:2]
    prev = extract(images[-1], cfg)
    jaxglue.match(params, (prev.kpts, prev.kpts), (prev.desc, prev.desc), None, image_size=(H, W), pad_to=512)
    ext, mat = [], []
    for _ in range(repeats):
        for im in images:
            ext.append(timed(lambda: extract(im, cfg), 1))
            f = extract(im, cfg)
            mat.append(timed(lambda: jaxglue.match(params, (prev.kpts, f.kpts), (prev.desc, f.desc), None,
                                                   image_size=(H, W), pad_to=512), 1))
            prev = f
    out["extract_ms"], out["extract_faults"] = (float(np.median([e[i] for e in ext])) for i in (0, 1))
    out["frame_match_ms"], out["frame_match_faults"] = (float(np.median([m[i] for m in mat])) for i in (0, 1))
    feats = [extract(im, cfg) for im in images[:2]]
    a, b = max(feats, key=lambda f: len(f.kpts)), feats[1]
    rng = np.random.default_rng(0)
    for n in keypoints:
        ka, kb = (np.resize(f.kpts, (n, 2)) + rng.uniform(0, 2, (n, 2)).astype(np.float32) for f in (a, b))
        da, db = (np.resize(f.desc, (n, f.desc.shape[1])) for f in (a, b))
        call = lambda: jaxglue.match(params, (ka, kb), (da, db), None, image_size=(H, W))  # noqa: E731
        call()
        out[f"match{n}_ms"], out[f"match{n}_faults"] = timed(call, repeats)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="a TUM-format sequence")
    ap.add_argument("--keypoints", type=int, nargs="+", default=[512, 2048])
    ap.add_argument("--rounds", type=int, default=3, help="alternating process pairs")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--hugetlb", action="store_true", help="also processes with GLIBC_TUNABLES=glibc.malloc.hugetlb=1")
    ap.add_argument("--out", help="write the rows as JSON here")
    ap.add_argument("--arenas", action="store_true", help="also processes with tune_allocator(arenas=1)")
    ap.add_argument("--child", choices=("default", "tuned", "tuned1"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.data, args.keypoints, args.child != "default", args.repeats,
                               1 if args.child == "tuned1" else None)))
        return 0
    if not Path(args.data).is_dir():
        print(f"error: --data {args.data}: not a folder", file=sys.stderr)
        return 2
    from jaxglue.precision import cpu_info

    print(cpu_info().describe())
    kinds = [("default", "default", {}), ("tuned", "tuned", {})]
    if args.arenas:
        kinds.append(("tuned, one arena", "tuned1", {}))
    if args.hugetlb:
        kinds.append(("default + hugetlb", "default", {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}))
    rows = []
    for r in range(args.rounds):
        for label, mode, env in kinds:
            cmd = [sys.executable, __file__, "--child", mode, "--data", args.data, "--repeats", str(args.repeats),
                   "--keypoints", *map(str, args.keypoints)]
            res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **env}, cwd=ROOT)
            if res.returncode:
                print(res.stderr[-2000:], file=sys.stderr)
                return 1
            row = {"round": r, "kind": label, **json.loads(res.stdout.strip().splitlines()[-1])}
            rows.append(row)
            parts = [f"extract {row['extract_ms']:.1f} ms ({row['extract_faults']:.0f} faults)",
                     f"its match {row['frame_match_ms']:.1f} ms ({row['frame_match_faults']:.0f})"]
            parts += [f"match N={n} {row[f'match{n}_ms']:.1f} ms ({row[f'match{n}_faults']:.0f})" for n in args.keypoints]
            print(f"round {r} {label:18s} " + ", ".join(parts), flush=True)
    import numpy as np

    print("\nmedians over rounds:")
    for label, _, _ in kinds:
        sel = [x for x in rows if x["kind"] == label]
        keys = ["extract", "frame_match"] + [f"match{n}" for n in args.keypoints]
        print(f"  {label:18s} " + ", ".join(
            f"{k} {np.median([x[k + '_ms'] for x in sel]):.1f} ms ({np.median([x[k + '_faults'] for x in sel]):.0f} faults)"
            for k in keys))
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
