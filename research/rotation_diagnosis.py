"""Why does a model's rotation trail mutual NN's? Match sets split by keypoint depth, and GT sources.

    python research/rotation_diagnosis.py [--ckpt pretrained] [--dataset tum]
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
- ``mutual NN, no depth only``: mutual NN's matches on keypoints without depth alone;
- ``model, label-correct only`` / ``mutual NN, label-correct only``: only matches that agree
  with the depth labels.

Then, over all those pairs, the model's and mutual NN's rotation AUC@5 against four GT poses:
the dataset's raw pose, the evaluation's (refined from mutual-NN matches, ``--refine-gt``),
and the pose refined in the same way from the model's matches or from both methods' matches
(``groundtruth.refine_relative_pose``; the raw pose where a refinement is not accepted). If
the GT's refinement favoured mutual NN, the gap would shrink or turn under the model's.

Also printed, over all those pairs: every matched keypoint by its depth label (correct,
labelled unmatched, another keypoint, ignored) with its distance to the GT epipolar line, and
whether an estimate is pulled toward the prior: the mean component of its rotation error along
the axis of the prior's rotation error (0 for a matcher that ignores the prior).

It is a diagnosis, not a matcher. Nothing is timed.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from jaxglue import baselines, estimation, groundtruth
from jaxglue import evaluation as ev
from jaxglue import geometry
from jaxglue.data.motion import pose_with_error

SETS = ("model", "mutual NN", "model, depth only", "mutual NN, depth only",
        "model + mutual NN without depth", "mutual NN, no depth only",
        "model, label-correct only", "mutual NN, label-correct only")
LABEL_CLASSES = ("correct", "labelled unmatched", "another keypoint", "ignored (no depth or ambiguous)")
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


def match_sets(m_model: np.ndarray, m_mnn: np.ndarray, has_depth: np.ndarray,
               gt: np.ndarray) -> dict[str, np.ndarray]:
    """The matches0 arrays [N_A] (-1 = unmatched) of SETS, described in the module docstring;
    gt: [N_A] the depth labels (index, -1 unmatched, -2 ignored)."""
    free = (~has_depth) & (m_model < 0) & ~np.isin(m_mnn, m_model[m_model >= 0])
    return {"model": m_model, "mutual NN": m_mnn,
            "model, depth only": np.where(has_depth, m_model, -1),
            "mutual NN, depth only": np.where(has_depth, m_mnn, -1),
            "model + mutual NN without depth": np.where(m_model >= 0, m_model, np.where(free, m_mnn, -1)),
            "mutual NN, no depth only": np.where(has_depth, -1, m_mnn),
            "model, label-correct only": np.where(m_model == gt, m_model, -1),
            "mutual NN, label-correct only": np.where(m_mnn == gt, m_mnn, -1)}


def label_classes(m0: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean [N_A] masks of the matched keypoints in each of LABEL_CLASSES."""
    on = m0 >= 0
    return {LABEL_CLASSES[0]: on & (m0 == gt), LABEL_CLASSES[1]: on & (gt == -1),
            LABEL_CLASSES[2]: on & (gt >= 0) & (m0 != gt), LABEL_CLASSES[3]: on & (gt < -1)}


def epipolar_px(kpts0: np.ndarray, kpts1: np.ndarray, K0, K1, T_01) -> np.ndarray:
    """Distance (px) of kpts1 [M, 2] from the epipolar lines of kpts0 [M, 2] under T_01."""
    F = np.asarray(geometry.fundamental_matrix(np.asarray(K0, np.float64), np.asarray(K1, np.float64),
                                               np.asarray(T_01, np.float64)), np.float64)
    lines = np.c_[kpts0, np.ones(len(kpts0))] @ F.T
    return np.abs((lines * np.c_[kpts1, np.ones(len(kpts1))]).sum(1)) / np.linalg.norm(lines[:, :2], axis=1)


def along_axis_deg(R_est: np.ndarray, R_gt: np.ndarray, R_prior: np.ndarray) -> float:
    """Component (deg) of R_est's error (a rotation vector, R_est R_gt^T) along the axis of the
    prior's error R_prior R_gt^T: positive = toward the prior."""
    e = np.asarray(geometry.so3_log(np.asarray(R_est, np.float64) @ R_gt.T), np.float64)
    p = np.asarray(geometry.so3_log(np.asarray(R_prior, np.float64) @ R_gt.T), np.float64)
    return float(np.degrees(e @ p / np.linalg.norm(p)))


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


def as_degrees(errors) -> np.ndarray:
    """Rotation errors with a failed estimate (inf) counted as 180 degrees."""
    return np.array([x if np.isfinite(x) else 180.0 for x in errors])


def auc5(errors) -> float:
    """Rotation AUC@5 in percent (failures count as 180 degrees)."""
    return 100 * estimation.pose_auc(as_degrees(errors), (5.0,))[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--ckpt", default="pretrained")
    ap.add_argument("--dataset", default="tum")
    ap.add_argument("--data-root", default="../shared/data/tum_fr1_rpy_full")
    ap.add_argument("--gaps", type=gap_range, nargs="+", default=[(1, 5), (6, 10)])
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--prior-error", default="1/1", help="ROT_DEG/TRANS_CM added to the GT pose")
    ap.add_argument("--ransac-conf", type=float, default=ev.EvalConfig.ransac_conf,
                    help="RANSAC confidence (a higher one makes OpenCV draw more samples before it stops)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats: expected at least 1, got {args.repeats}")
    (level,) = ev.parse_noise_levels(args.prior_error)
    if level.name == "dataset":
        ap.error("--prior-error: expected ROT_DEG/TRANS_CM")
    if not 0 < args.ransac_conf < 1:
        ap.error(f"--ransac-conf: expected a number in (0, 1), got {args.ransac_conf}")
    try:
        name, params, meta = ev.resolve_checkpoint(args.ckpt)
        dcfg = ev.data_config_for([meta], {"dataset": args.dataset, "data_root": args.data_root})
        ds = ev.evaluation_pairs(dcfg, "test", None)
    except ev.EvaluationError as e:
        raise SystemExit(str(e)) from None
    cfg = ev.EvalConfig(ransac_conf=args.ransac_conf)
    method = ev.model_method(name, params)
    threshold = params.config.match_threshold
    errs = {g: {s: [] for s in SETS} for g in args.gaps}
    counts = {g: {s: [] for s in SETS} for g in args.gaps}
    gt_errs = {(m, src): [] for m in ("model", "mutual NN") for src in GT_SOURCES}
    accepted = {src: 0 for src in GT_SOURCES[2:]}
    pairs = 0
    label_stats = {(m, c): [0, 0, 0] for m in ("model", "mutual NN") for c in LABEL_CLASSES}  # n, < 1 px, > 2 px
    toward_prior = {"model": [], "mutual NN": []}
    for k in range(len(ds)):
        pair = ds.eval_pair(k)
        groups = [g for g in args.gaps if g[0] <= pair.gap <= g[1]]
        if not groups:
            continue
        if pair.kind != "pose":
            raise SystemExit(f"--dataset: {args.dataset} has no relative-pose pairs")
        T_prior = pose_with_error(pair.T_gt, level.rot_deg, level.trans_cm / 100, np.random.default_rng(k))
        m0, s0 = method.run(pair, ev.prior_from_pose(pair, T_prior))
        m_model = np.where(np.asarray(s0) > threshold, np.asarray(m0), -1)
        m_mnn = np.asarray(baselines.mutual_nearest_neighbour(pair.feats0.desc, pair.feats1.desc))
        gt = np.asarray(pair.gt_matches0)
        sets = match_sets(m_model, m_mnn, np.asarray(pair.z0) > 0, gt)
        for m in ("model", "mutual NN"):
            for c, sel in label_classes(sets[m], gt).items():
                i = np.nonzero(sel)[0]
                d = epipolar_px(pair.feats0.kpts[i], pair.feats1.kpts[sets[m][i]], pair.K0, pair.K1, pair.T_gt)
                st = label_stats[(m, c)]
                st[0] += len(i)
                st[1] += int((d < 1).sum())
                st[2] += int((d > 2).sum())
        gts = gt_poses(pair, sets, accepted)
        pairs += 1
        for s, m in sets.items():
            i = np.nonzero(m >= 0)[0]
            p0, p1 = pair.feats0.kpts[i], pair.feats1.kpts[m[i]]
            for r in range(args.repeats):
                est = estimation.estimate_relative_pose(p0, p1, pair.K0, pair.K1, cfg.ransac_px, cfg.ransac_conf,
                                                        None if r == 0 else 1000 * k + r, cfg.pose_estimator)
                for g in groups:
                    errs[g][s].append(estimation.relative_pose_error(est, pair.T_gt)[0])
                if s in ("model", "mutual NN"):
                    for src, T in gts.items():
                        gt_errs[(s, src)].append(estimation.relative_pose_error(est, T)[0])
                    if est is not None:
                        toward_prior[s].append(along_axis_deg(est.R, np.asarray(pair.T_gt)[:3, :3], T_prior[:3, :3]))
            for g in groups:
                counts[g][s].append(int((m >= 0).sum()))
    print(f"{name} (conf. > {threshold:g}), {args.dataset} test pairs, prior {level.name}, RANSAC "
          f"(confidence {cfg.ransac_conf}), {args.repeats} estimates per pair")
    for g in args.gaps:
        n = len(counts[g]["model"])
        if n == 0:
            print(f"gaps {g[0]}-{g[1]}: no pairs")
            continue
        for s in SETS:
            print(f"gaps {g[0]}-{g[1]} ({n} pairs)  {s:32s} matches {np.mean(counts[g][s]):6.1f}  "
                  f"rot AUC@5 {auc5(errs[g][s]):5.1f}  median {np.median(as_degrees(errs[g][s])):.2f} deg")
    print(f"all {pairs} pairs, rotation AUC@5 against each GT pose (refinements accepted: "
          f"{', '.join(f'{k} {v}' for k, v in accepted.items())}):")
    for src in GT_SOURCES:
        a, b = (auc5(gt_errs[(m, src)]) for m in ("model", "mutual NN"))
        print(f"  GT {src:44s} model {a:5.1f}  mutual NN {b:5.1f}  model - mutual NN {a - b:+5.1f}")
    print(f"matches per pair by depth label, with their distance to the GT epipolar line:")
    for (m, c), (n, near, far) in label_stats.items():
        print(f"  {m:9s} {c:33s} {n / pairs:6.1f}   < 1 px {near / max(n, 1):.2f}   > 2 px {far / max(n, 1):.2f}")
    print("rotation error along the prior's error axis (deg, mean and standard error over the estimates):")
    for m, v in toward_prior.items():
        v = np.array(v)
        print(f"  {m:9s} {v.mean():+.3f} ({v.std() / np.sqrt(len(v)):.3f}), {len(v)} estimates")
    return 0


if __name__ == "__main__":
    sys.exit(main())
