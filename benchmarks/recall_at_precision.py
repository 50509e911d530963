"""Each model's recall at a baseline's precision, from an evaluate.py run.

    python benchmarks/recall_at_precision.py runs/eval-holo [--baseline "mutual NN"]

The argument is evaluate.py's --out folder (or its results.json). Its `f1_curve` holds each
model's precision and recall summed over the pairs at every confidence threshold (0, 0.05, ...,
0.95; the first prior level), its `methods` the baseline's. This prints the recall where the
model's precision equals the baseline's (linear interpolation between the two thresholds around
it; "not reached" when the model is below that precision at every threshold, "above" when it is
above it at threshold 0, where its recall is then the one printed). Issue 31's target: within 5
points of mutual NN's recall at mutual NN's precision.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def recall_at(P: np.ndarray, R: np.ndarray, target: float) -> tuple[float, str]:
    """Recall where precision P (rising with the threshold, not strictly) first reaches `target`."""
    if P[0] >= target:
        return float(R[0]), "above"
    for k in range(1, len(P)):
        if P[k] >= target:
            w = (target - P[k - 1]) / max(P[k] - P[k - 1], 1e-12)
            return float(R[k - 1] + w * (R[k] - R[k - 1])), "interpolated"
    return float("nan"), "not reached"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="evaluate.py's --out folder or its results.json")
    ap.add_argument("--baseline", default="mutual NN", help="method whose precision is matched")
    args = ap.parse_args(argv)
    path = args.run / "results.json" if args.run.is_dir() else args.run
    if not path.is_file():
        print(f"run: {path} not found (expected evaluate.py's --out folder or results.json)", file=sys.stderr)
        return 1
    res = json.loads(path.read_text())
    if args.baseline not in res["methods"]:
        print(f"--baseline: {args.baseline!r} is not in {sorted(res['methods'])}", file=sys.stderr)
        return 1
    base = res["methods"][args.baseline]
    Pb, Rb = base["precision"], base["recall"]
    print(f"{res['pairs']} pairs; {args.baseline}: P {100 * Pb:.1f} R {100 * Rb:.1f}")
    for m, curve in res["f1_curve"].items():
        P, R = np.asarray(curve["precision"]), np.asarray(curve["recall"])
        r, how = recall_at(P, R, Pb)
        print(f"{m}: recall {100 * r:.1f} at precision {100 * Pb:.1f} ({how}; "
              f"{100 * (r - Rb):+.1f} vs {args.baseline}); at threshold 0: P {100 * P[0]:.1f} R {100 * R[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
