"""Which matches carry the rotation? A model's and mutual NN's, split by keypoint depth.

    python benchmarks/pose_by_keypoint_depth.py [--ckpt pretrained] [--dataset tum]
        [--data-root ../shared/data/tum_fr1_rpy_full] [--gaps 1-5 6-10] [--repeats 6]
        [--prior-error 1/1]

On the real test pairs of a checkpoint's split (``evaluate.py``'s pairs, labels and RANSAC),
estimates the relative pose from six match sets and prints each one's rotation AUC@5 (mean of
``--repeats`` estimates per pair: the first in keypoint order, the others in seeded orders)
and matches per pair, per frame-gap range:

- ``model``: the model's matches at its match_threshold, the prior at ``--prior-error``
  (GT pose + exactly that many degrees / cm, a new direction per pair);
- ``mutual NN``;
- ``model, depth only`` / ``mutual NN, depth only``: only keypoints of image A with depth
  (the ones the depth labels score);
- ``model + mutual NN without depth``: the model's matches plus mutual NN's matches on
  keypoints of A without depth that the model left unmatched (targets not already used);
- ``mutual NN, no depth only``: mutual NN's matches on keypoints without depth alone.

It is a diagnosis, not a matcher: it asks whether the keypoints that depth labels ignore
(far background, sensor holes) decide the rotation. Nothing is timed.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from jaxglue import baselines, estimation
from jaxglue import evaluation as ev

SETS = ("model", "mutual NN", "model, depth only", "mutual NN, depth only",
        "model + mutual NN without depth", "mutual NN, no depth only")


def gap_range(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(v) for v in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO-HI frame gaps (e.g. 1-5), got {text!r}") from None
    if lo < 1 or hi < lo:
        raise argparse.ArgumentTypeError(f"expected 1 <= LO <= HI, got {text!r}")
    return lo, hi


def match_sets(m_model: np.ndarray, m_mnn: np.ndarray, has_depth: np.ndarray) -> dict[str, np.ndarray]:
    """The six matches0 arrays [N_A] (-1 = unmatched) described in the module docstring."""
    free = (~has_depth) & (m_model < 0) & ~np.isin(m_mnn, m_model[m_model >= 0])
    return {"model": m_model, "mutual NN": m_mnn,
            "model, depth only": np.where(has_depth, m_model, -1),
            "mutual NN, depth only": np.where(has_depth, m_mnn, -1),
            "model + mutual NN without depth": np.where(m_model >= 0, m_model, np.where(free, m_mnn, -1)),
            "mutual NN, no depth only": np.where(has_depth, -1, m_mnn)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--ckpt", default="pretrained")
    ap.add_argument("--dataset", default="tum")
    ap.add_argument("--data-root", default="../shared/data/tum_fr1_rpy_full")
    ap.add_argument("--gaps", type=gap_range, nargs="+", default=[(1, 5), (6, 10)])
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--prior-error", default="1/1", help="ROT_DEG/TRANS_CM added to the GT pose")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats: expected at least 1, got {args.repeats}")
    (level,) = ev.parse_noise_levels(args.prior_error)
    if level.name == "dataset":
        ap.error("--prior-error: expected ROT_DEG/TRANS_CM")
    try:
        name, params, meta = ev.resolve_checkpoint(args.ckpt)
        dcfg = ev.data_config_for([meta], {"dataset": args.dataset, "data_root": args.data_root})
        ds = ev.evaluation_pairs(dcfg, "test", None)
    except ev.EvaluationError as e:
        raise SystemExit(str(e)) from None
    cfg = ev.EvalConfig()
    method = ev.model_method(name, params)
    threshold = params.config.match_threshold
    errs = {g: {s: [] for s in SETS} for g in args.gaps}
    counts = {g: {s: [] for s in SETS} for g in args.gaps}
    for k in range(len(ds)):
        pair = ds.eval_pair(k)
        groups = [g for g in args.gaps if g[0] <= pair.gap <= g[1]]
        if not groups:
            continue
        if pair.kind != "pose":
            raise SystemExit(f"--dataset: {args.dataset} has no relative-pose pairs")
        prior = ev.pair_prior(pair, level, np.random.default_rng(k))
        m0, s0 = method.run(pair, prior)
        m_model = np.where(np.asarray(s0) > threshold, np.asarray(m0), -1)
        m_mnn = np.asarray(baselines.mutual_nearest_neighbour(pair.feats0.desc, pair.feats1.desc))
        for s, m in match_sets(m_model, m_mnn, np.asarray(pair.z0) > 0).items():
            e = [ev.pose_result(pair, m, cfg, order_seed=None if r == 0 else 1000 * k + r)["err_R"]
                 for r in range(args.repeats)]
            for g in groups:
                counts[g][s].append(int((m >= 0).sum()))
                errs[g][s].extend(e)
    print(f"{name} (conf. > {threshold:g}), {args.dataset} test pairs, prior {level.name}, RANSAC, "
          f"{args.repeats} estimates per pair")
    for g in args.gaps:
        n = len(counts[g]["model"])
        if n == 0:
            print(f"gaps {g[0]}-{g[1]}: no pairs")
            continue
        for s in SETS:
            e = np.array([x if x is not None and np.isfinite(x) else 180.0 for x in errs[g][s]])
            auc = 100 * estimation.pose_auc(e, (5.0,))[0]
            print(f"gaps {g[0]}-{g[1]} ({n} pairs)  {s:32s} matches {np.mean(counts[g][s]):6.1f}  "
                  f"rot AUC@5 {auc:5.1f}  median {np.median(e):.2f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
