"""The F1 difference of two methods on the same frame pairs, with a paired-bootstrap interval.

    python benchmarks/paired_f1.py runs/a/pairs.jsonl:MODEL_A runs/b/pairs.jsonl:MODEL_B \
        [--level 1deg/1cm] [--resamples 2000]

Each side is an evaluate.py pairs.jsonl and a method name in it (a model's row name, e.g.
``xs128-tum-syn-t50`` or ``xs128-tum-syn-t50 prior=None``, or a baseline such as ``mutual NN``).
Pairs are matched by name (a resized camera's "@WxH" suffix ignored). F1 is pooled over the pairs
(sum of TP / FP / FN, as evaluate.py reports it); the interval resamples the common pairs with
replacement, the same draw for both methods, so the pair-to-pair spread that both share cancels.
Rows that take no prior (``prior=None``, mutual NN, FLANN) have one count and use it at every level.
"""
from __future__ import annotations

import argparse
import json
import re
import sys

import numpy as np


def read_counts(spec: str, level: str) -> dict[str, tuple[int, int, int]]:
    """{pair name: (tp, fp, fn)} of `path:method` at `level`."""
    path, sep, method = spec.partition(":")
    if not sep or not method:
        sys.exit(f"{spec!r}: expected PAIRS.jsonl:METHOD")
    out = {}
    with open(path) as f:
        for line in f:
            row = json.loads(line)
            methods = row["methods"]
            if method not in methods:
                sys.exit(f"{path}: no method {method!r}; it has {', '.join(sorted(methods))}")
            m = methods[method]
            levels = m.get("levels") or {}
            if level in levels:
                c = levels[level]
            elif len(levels) == 1:  # a row that takes no prior: one count, filed under the first level
                c = next(iter(levels.values()))
            else:
                sys.exit(f"{path}: {method!r} has no level {level!r}; it has {', '.join(levels) or 'none'}")
            out[re.sub(r"@\d+x\d+", "", row["name"])] = tuple(int(v) for v in c[:3])
    return out


def pooled_f1(c: np.ndarray) -> np.ndarray:
    """Pooled F1 of counts [..., P, 3] (tp, fp, fn) summed over the pairs axis."""
    tp, fp, fn = np.moveaxis(c.sum(-2), -1, 0).astype(np.float64)
    return 2 * tp / np.maximum(2 * tp + fp + fn, 1)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", help="PAIRS.jsonl:METHOD")
    ap.add_argument("b", help="PAIRS.jsonl:METHOD")
    ap.add_argument("--level", default="1deg/1cm", help="prior level of rows that have levels")
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    a, b = read_counts(args.a, args.level), read_counts(args.b, args.level)
    common = sorted(set(a) & set(b))
    if not common:
        sys.exit("no frame pair in common")
    ca = np.array([a[n] for n in common])
    cb = np.array([b[n] for n in common])
    idx = np.random.default_rng(args.seed).integers(0, len(common), (args.resamples, len(common)))
    diff = 100 * (pooled_f1(ca[idx]) - pooled_f1(cb[idx]))
    lo, hi = np.percentile(diff, [2.5, 97.5])
    fa, fb = 100 * pooled_f1(ca), 100 * pooled_f1(cb)
    print(f"{len(common)} common pairs, level {args.level}: A {fa:.1f}, B {fb:.1f}, "
          f"A - B {fa - fb:+.1f} [{lo:+.1f}, {hi:+.1f}] (95 % paired bootstrap, {args.resamples} resamples); "
          f"A ahead in {np.mean(diff > 0):.1%} of resamples")


if __name__ == "__main__":
    main()
