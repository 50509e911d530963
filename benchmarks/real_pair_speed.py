"""ms per ``jaxglue.match`` call on one real pair, for comparing two versions of jaxglue.

    python benchmarks/real_pair_speed.py [--keypoints 512 1024 2048] [--compute-dtype bfloat16 float32]
    PYTHONPATH=/path/to/other/checkout python benchmarks/real_pair_speed.py ...   # the other version

The pair: TUM frames 0 and 3 of the shared sample, the top N keypoints of the features the model
takes (SIFT for 128-d descriptors, ORB for 256-d) with random fill-in to exactly N, the prior
from depth and the GT pose. Prints one JSON line: the median ms of ``--repeats`` calls after
3 warm-up calls, and the match count, per dtype and N. The host is shared and noisy: alternate
the two versions' processes several times and compare the medians run by run, or use
``benchmarks/ab_versions.py``, which alternates single calls of the two versions in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from match_speed import tum_pair  # noqa: E402

import jaxglue  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_rpy"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    shared = Path(os.environ.get("JAXGLUE_SHARED_DATA") or DEFAULT_DATA.parent)
    p.add_argument("--data", type=Path, default=shared / "tum_fr1_rpy", help="a TUM-format sequence folder")
    p.add_argument("--ckpt", default="pretrained")
    p.add_argument("--keypoints", type=int, nargs="+", default=[512, 1024, 2048])
    p.add_argument("--compute-dtype", nargs="+", default=["bfloat16", "float32"],
                   choices=jaxglue.precision.COMPUTE_DTYPES)
    p.add_argument("--repeats", type=int, default=7)
    a = p.parse_args()
    out: dict = {"jaxglue": jaxglue.__file__}
    for dtype in a.compute_dtype:
        params = jaxglue.load(a.ckpt, compute_dtype=dtype)
        for n in a.keypoints:
            pair = tum_pair(params.config, n, a.data)
            if pair is None:
                p.error(f"--data: {a.data} is not a TUM-format sequence, or the model's descriptors fit no extractor")
            kpts, desc, prior, size = pair

            def call():
                return jaxglue.match(params, kpts, desc, prior, image_size=size)

            for _ in range(3):
                call()
            ts = []
            for _ in range(a.repeats):
                t = time.perf_counter()
                call()
                ts.append(1e3 * (time.perf_counter() - t))
            out[f"{dtype}@{n}"] = float(np.median(ts))
            out[f"matches {dtype}@{n}"] = int((call().matches0 >= 0).sum())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
