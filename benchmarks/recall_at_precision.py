"""Each model's recall at a baseline's precision, from an evaluate.py pairs.jsonl.

    python benchmarks/recall_at_precision.py runs/eval-holo/pairs.jsonl [--baseline "mutual NN"]

evaluate.py stores, per pair and model, (TP, FP, FN) at every confidence threshold of its F1
curve (0, 0.05, ..., 0.95; the first prior level). Summed over the pairs they give the model's
precision-recall curve; this prints the recall where the model's precision equals the
baseline's (linear interpolation between the two thresholds around it; "not reached" when the
model is below that precision at every threshold, "above" when it is above it at threshold 0,
where its recall is then the one printed). Issue 31's target: within 5 points of mutual NN's
recall at mutual NN's precision.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def totals(rows: list[dict], method: str, key: str) -> np.ndarray:
    """Summed (TP, FP, FN) of `method` over `rows`: [3] for "levels" (first level), [T, 3] for "curve"."""
    acc = None
    for r in rows:
        d = r["methods"][method]
        x = np.asarray(next(iter(d["levels"].values())) if key == "levels" else d["curve"], np.float64)
        acc = x if acc is None else acc + x
    return acc


def precision_recall(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tp, fp, fn = c[..., 0], c[..., 1], c[..., 2]
    return tp / np.maximum(tp + fp, 1), tp / np.maximum(tp + fn, 1)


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
    ap.add_argument("pairs", help="pairs.jsonl written by evaluate.py")
    ap.add_argument("--baseline", default="mutual NN", help="method whose precision is matched")
    args = ap.parse_args(argv)
    rows = [json.loads(line) for line in open(args.pairs)]
    if not rows:
        print(f"{args.pairs}: no pairs", file=sys.stderr)
        return 1
    methods = rows[0]["methods"]
    if args.baseline not in methods:
        print(f"--baseline: {args.baseline!r} is not in {sorted(methods)}", file=sys.stderr)
        return 1
    Pb, Rb = precision_recall(totals(rows, args.baseline, "levels"))
    print(f"{len(rows)} pairs; {args.baseline}: P {100 * Pb:.1f} R {100 * Rb:.1f}")
    for m, d in methods.items():
        if "curve" not in d:
            continue
        P, R = precision_recall(totals(rows, m, "curve"))
        r, how = recall_at(P, R, float(Pb))
        print(f"{m}: recall {100 * r:.1f} at precision {100 * Pb:.1f} ({how}; "
              f"{100 * (r - Rb):+.1f} vs {args.baseline}); at threshold 0: P {100 * P[0]:.1f} R {100 * R[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
