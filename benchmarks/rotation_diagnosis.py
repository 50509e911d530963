"""Why does a model's rotation trail mutual NN's? Match sets split by keypoint depth, and GT sources.

    python benchmarks/rotation_diagnosis.py [--ckpt pretrained] [--dataset tum]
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

Then, over all those pairs, the model's and mutual NN's rotation AUC@5 against four GT poses:
the dataset's raw pose, the evaluation's (refined from mutual-NN matches, ``--refine-gt``),
and the pose refined in the same way from the model's matches or from both methods' matches
(``groundtruth.refine_relative_pose``; the raw pose where a refinement is not accepted). If
the GT's refinement favoured mutual NN, the gap would shrink or turn under the model's.

It is a diagnosis, not a matcher. Nothing is timed.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from jaxglue import baselines, estimation, groundtruth
from jaxglue import evaluation as ev

SETS = ("model", "mutual NN", "model, depth only", "mutual NN, depth only",
        "model + mutual NN without depth", "mutual NN, no depth only")
GT_SOURCES = ("raw", "refined from mutual NN (the evaluation's)", "refined from the model",
              "refined from both")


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


def gt_poses(pair, sets: dict[str, np.ndarray], accepted: dict[str, int]) -> dict[str, np.ndarray]:
    """The pair's GT pose from each of GT_SOURCES ([4, 4]); counts accepted refinements."""
    raw = pair.T_gt if pair.T_gt_raw is None else pair.T_gt_raw
    m_model, m_mnn = sets["model"], sets["mutual NN"]
    both = np.where(m_model >= 0, m_model, np.where(np.isin(m_mnn, m_model[m_model >= 0]), -1, m_mnn))
    out = {GT_SOURCES[0]: raw, GT_SOURCES[1]: pair.T_gt}
    for src, m in ((GT_SOURCES[2], m_model), (GT_SOURCES[3], both)):
        ref = groundtruth.refine_relative_pose(pair.feats0.kpts, pair.z0, pair.feats1.kpts, m, pair.K0, pair.K1, raw)
        out[src] = ref.T_01 if ref.accepted else raw
        accepted[src] += int(ref.accepted)
    return out


def auc5(errors) -> float:
    """Rotation AUC@5 in percent; a failed estimate (inf) counts as 180 degrees."""
    e = np.array([x if np.isfinite(x) else 180.0 for x in errors])
    return 100 * estimation.pose_auc(e, (5.0,))[0]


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
    gt_errs = {(m, src): [] for m in ("model", "mutual NN") for src in GT_SOURCES}
    accepted = {src: 0 for src in GT_SOURCES[2:]}
    pairs = 0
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
        sets = match_sets(m_model, m_mnn, np.asarray(pair.z0) > 0)
        gts = gt_poses(pair, sets, accepted)
        pairs += 1
        for s, m in sets.items():
            _, p0, p1 = ev._matched(pair, m)
            for r in range(args.repeats):
                est = estimation.estimate_relative_pose(p0, p1, pair.K0, pair.K1, cfg.ransac_px, cfg.ransac_conf,
                                                        None if r == 0 else 1000 * k + r, cfg.pose_estimator)
                for g in groups:
                    errs[g][s].append(estimation.relative_pose_error(est, pair.T_gt)[0])
                if s in ("model", "mutual NN"):
                    for src, T in gts.items():
                        gt_errs[(s, src)].append(estimation.relative_pose_error(est, T)[0])
            for g in groups:
                counts[g][s].append(int((m >= 0).sum()))
    print(f"{name} (conf. > {threshold:g}), {args.dataset} test pairs, prior {level.name}, RANSAC, "
          f"{args.repeats} estimates per pair")
    for g in args.gaps:
        n = len(counts[g]["model"])
        if n == 0:
            print(f"gaps {g[0]}-{g[1]}: no pairs")
            continue
        for s in SETS:
            e = np.array([x if np.isfinite(x) else 180.0 for x in errs[g][s]])
            auc = auc5(errs[g][s])
            print(f"gaps {g[0]}-{g[1]} ({n} pairs)  {s:32s} matches {np.mean(counts[g][s]):6.1f}  "
                  f"rot AUC@5 {auc:5.1f}  median {np.median(e):.2f} deg")
    print(f"all {pairs} pairs, rotation AUC@5 against each GT pose (refinements accepted: "
          f"{', '.join(f'{k} {v}' for k, v in accepted.items())}):")
    for src in GT_SOURCES:
        a, b = (auc5(gt_errs[(m, src)]) for m in ("model", "mutual NN"))
        print(f"  GT {src:44s} model {a:5.1f}  mutual NN {b:5.1f}  model - mutual NN {a - b:+5.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
