"""Evaluate jaxglue checkpoints against baselines: ``python evaluate.py --ckpt RUN_DIR``.

Every checkpoint and the baselines (mutual NN, FLANN + ratio test, guided matching around the
prior's prediction) run on the same pairs and keypoints of the dataset's test split, under a
named protocol (--protocol standard, the default, or project: jaxglue/protocol.py). Printed:
one markdown table (P/R/F1 at the confidence threshold, pose AUC from RANSAC essential
matrices, rotation-only AUC, homography corner error / accuracy, ms per pair), the F1 by prior
quality, and the results per frame gap with a ground-truth error proxy. Written to --out:
results.json, pairs.jsonl (per pair), results.md, f1_threshold.png, prior_noise.png,
per_gap.png and, with --viz K, match and attention pictures in viz/.

Without --dataset the checkpoint's training data is used (same synthetic world and cache).
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Evaluate jaxglue checkpoints against matching baselines.",
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--ckpt", action="append", default=[],
                    help="training run folder (its best/ model) or model folder; repeat to compare several")
    ap.add_argument("--compute-dtype", nargs="+", choices=("auto", "float32", "bfloat16"), default=None,
                    help="run every checkpoint with these matrix-product dtypes, one row each (default: "
                         "auto = bfloat16 where the CPU has AMX/AVX512-BF16 units, else float32; see docs/speed.md)")
    d = ap.add_argument_group("data (default: the first checkpoint's training data)")
    d.add_argument("--dataset", default=None,
                   help="synthetic | eth3d | tum | interiornet | hpatches | homography, or several joined by commas")
    d.add_argument("--data-root", default=None, help="dataset folder(s), comma-separated")
    d.add_argument("--cache-dir", default=None, help="features and pair lists (default: the checkpoint's, else cache)")
    d.add_argument("--split", choices=("test", "val", "train", "all"), default="test",
                   help="the split as in training (by sequence; a dataset with < 3 sequences or named in --test-frames "
                        "by frame ranges with guard bands between them), or 'all': the three splits together "
                        "(pairs with a frame in a guard band are in none of them)")
    d.add_argument("--keypoints", type=int, default=None, help="keypoints per image (default: the checkpoint's)")
    d.add_argument("--max-pairs-per-sequence", type=int, default=None,
                   help="pairs mined per sequence and split (a sequence split by frames mines its "
                        "train, val and test frames separately; default: the paper's per dataset)")
    d.add_argument("--limit", type=int, default=None, help="evaluate at most this many pairs (evenly spaced)")
    d.add_argument("--test-frames", default=None,
                   help="test frames of one-sequence datasets, NAME=START:END (default: the checkpoint's, else the last 20 %%)")
    d.add_argument("--resize", default=None, metavar="WxH",
                   help="evaluate on the frames as a camera of WxH pixels sees them (scaled to cover, centre-"
                        "cropped, K adjusted), e.g. 1280x720 or 320x240: an unseen resolution")
    d.add_argument("--refine-gt", action=argparse.BooleanOptionalAction, default=None,
                   help="refine each pair's GT pose (default: as the checkpoint was trained)")
    m = ap.add_argument_group("metrics")
    m.add_argument("--protocol", choices=("standard", "project", "standard-position"), default="standard",
                   help="standard: the detector's raw top-N keypoints (no NMS, no fill-in), occluded keypoints near "
                        "a keypoint ignored, a wrong match into an ignored keypoint of either image not an FP; "
                        "project: training's keypoints (4-px NMS, random fill-in), A's label alone decides; "
                        "standard-position: standard with keypoints that share a position (SIFT's second "
                        "orientations) counted as one, so F1 does not depend on their row order "
                        "(jaxglue/protocol.py, docs/evaluation.md)")
    m.add_argument("--prior-gate", type=float, default=None, metavar="G",
                   help="every model drops the matches its prior rules out: squared Mahalanobis distance to the "
                        "prediction above G (9.21 = the 99%% chi-square gate; 0 = off; default: each model's own)")
    m.add_argument("--threshold", type=float, default=None,
                   help="model match confidence for P/R/F1 and geometry (default: each model's match_threshold, "
                        "what jaxglue.match uses: 0.65 for the shipped model)")
    m.add_argument("--guided-radius", type=float, nargs="+", default=[7.0, 15.0],
                   help="search radii (px) of the guided-matching baseline")
    m.add_argument("--prior-noise", default="dataset,0.5/1,1/2,2/4",
                   help="prior qualities: 'dataset' (the pair's own IMU / perturbed-GT / noisy-H prior) and "
                        "ROT_DEG/TRANS_CM errors added to the GT pose; the first one is the main table's")
    m.add_argument("--prior-covariance", action=argparse.BooleanOptionalAction, default=None,
                   help="at the ROT/TRANS levels the prior also states the error's covariance (per-keypoint widths, "
                        "for models trained with train.py --prior-covariance); 'dataset' stays a point prior. "
                        "Default: on when every --ckpt was trained with it (the shipped 'pretrained' was)")
    m.add_argument("--pose-estimator", default="ransac",
                   help="essential-matrix estimator: ransac (SuperGlue's protocol: OpenCV RANSAC, no refit) or "
                        "usac_accurate (OpenCV GC-RANSAC with local optimisation; faster, more accurate)")
    m.add_argument("--pose-repeats", type=int, default=1,
                   help="pose estimates per pair and method whose rotation / pose AUC is averaged: each after the "
                        "first draws the first --prior-noise level's error anew and hands the matches to RANSAC in "
                        "another order. One estimate moves rotation AUC@5 by several points with the draw alone; "
                        "use 5 or more to compare matchers on rotation")
    m.add_argument("--gt-support-px", type=float, default=1.5,
                   help="a frame gap's GT counts as supported when its error proxy is at most this")
    o = ap.add_argument_group("output")
    o.add_argument("--out", default=None, help="output folder (default: runs/eval-<time>)")
    m.add_argument("--without-prior", action=argparse.BooleanOptionalAction, default=True,
                   help="also run every prior model with prior=None (its own row)")
    m.add_argument("--two-pass", action="store_true",
                   help="also run every prior model without a motion estimate in two passes (jaxglue.two_pass), two "
                        "rows: 'two-pass', a fundamental matrix from its prior=None matches (RANSAC), then a second "
                        "pass with that epipolar prior; 'two-pass +depth', a PnP pose from them with the keypoints' "
                        "depths (RGB-D pairs; F elsewhere), then that point prior")
    o.add_argument("--viz", type=int, default=0, help="pictures per method (match pictures; attention for prior models)")
    o.add_argument("--seed", type=int, default=0, help="FLANN / prior-noise / RANSAC-order (repeats) seed")
    o.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


def _all_trained_with_covariance(ckpts: list[str]) -> bool:
    """--prior-covariance's default: whether every checkpoint records training with priors that
    state their covariance (False without checkpoints; a path that is no checkpoint counts as
    False here and is reported by the evaluation itself)."""
    from jaxglue.checkpoint import trained_with_prior_covariance

    def trained(c: str) -> bool:
        try:
            return trained_with_prior_covariance(c)
        except ValueError:
            return False

    return bool(ckpts) and all(trained(c) for c in ckpts)


def main(argv=None) -> int:
    args = parse_args(argv)
    # SIFT's pyramid reused frame to frame instead of faulted in again (speed only; jaxglue.runtime)
    from jaxglue.runtime import tune_allocator
    tune_allocator()
    from jaxglue.evaluation import EvalConfig, EvaluationError, evaluate_checkpoints, markdown_table, parse_noise_levels

    try:  # every flag is checked before any data is read
        if args.prior_covariance is None:
            args.prior_covariance = _all_trained_with_covariance(args.ckpt)
        cfg = EvalConfig(threshold=args.threshold, prior_gate=args.prior_gate, guided_radii=tuple(args.guided_radius),
                         prior_noise=tuple(parse_noise_levels(args.prior_noise)), gt_support_px=args.gt_support_px,
                         pose_estimator=args.pose_estimator, pose_repeats=args.pose_repeats, viz=args.viz,
                         without_prior=args.without_prior, two_pass=args.two_pass, protocol=args.protocol, seed=args.seed,
                         prior_covariance=args.prior_covariance)
        if args.limit is not None and args.limit < 1:
            raise ValueError(f"--limit: expected at least 1 pair, got {args.limit}")
        if not args.ckpt and not args.dataset:
            raise ValueError("--ckpt: give at least one checkpoint (or --dataset for the baselines alone)")
        out = Path(args.out or f"runs/eval-{datetime.now():%Y%m%d-%H%M%S}")
        overrides = {"dataset": args.dataset, "data_root": args.data_root, "cache_dir": args.cache_dir,
                     "keypoints": args.keypoints, "max_pairs": args.max_pairs_per_sequence,
                     "test_frames": args.test_frames, "refine_gt": args.refine_gt, "resize": args.resize}
        res, paths = evaluate_checkpoints(args.ckpt, overrides, args.split, args.limit, cfg, out,
                                          progress=not args.no_progress, compute_dtypes=args.compute_dtype)
    except (EvaluationError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(markdown_table(res, cfg))
    print("written: " + ", ".join(str(p) for p in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
