"""Why do two evaluation protocols disagree? Each factor's share, measured on the same pairs.

    python research/protocol_factors.py [--ckpt pretrained] [--data-root ../shared/data/tum_fr1_rpy_full]
        [--test-frames 450:540] [--pairs mined|gaps] [--prior-error 1/1] [--out runs/protocol-factors]

The ``project`` and ``standard`` protocols (jaxglue/protocol.py) differ in three things:
keypoints (4-px NMS and random fill-in vs the detector's raw top-N), label rules (occlusion
test at 5 % vs 10 % relative depth; an occluded keypoint near a keypoint unmatched vs ignored)
and counting (a wrong prediction into an ignored keypoint of B is an FP vs not counted). This
script scores mutual NN, FLANN ratio 0.7 and a checkpoint (with a prior of exactly
``--prior-error`` deg / cm on the GT pose, and with ``prior=None``) on one set of pairs under
every combination: 4 keypoint settings x 2 label rules x 2 counting rules, with the pairs and
their (refined) GT poses fixed, so that only the factor changes. Printed (and written to
``--out``/factors.md, factors.json): the path from ``project`` to ``standard`` one factor at a
time, each factor alone, and the label-free epipolar precision per keypoint setting.

``--pairs mined`` (default) takes evaluate.py's test pairs of the checkpoint's split (the
project's mining rules: overlap >= 0.3, >= 50 GT matches, refined GT); ``--pairs gaps`` takes
the independent evaluation's (i, i + k) for k = 1, 3, 5, 10, 40 evenly spaced per gap, with the
GT pose refined as evaluate.py refines it. CPU and settings are printed with the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jaxglue  # noqa: E402
from jaxglue import baselines, groundtruth  # noqa: E402
from jaxglue.data import read_tum  # noqa: E402
from jaxglue.data.motion import gt_relative_pose, pose_with_error  # noqa: E402
from jaxglue.data.pairs import FeatureCache, PairConfig, mine_pairs  # noqa: E402
from jaxglue.features import FeatureConfig  # noqa: E402
from jaxglue.metrics import MatchCounts, epipolar_correct, match_counts  # noqa: E402
from jaxglue.precision import cpu_info  # noqa: E402
from jaxglue.prior import prior_from_keypoint_depth  # noqa: E402

KEYPOINTS = {"NMS 4 + fill": (4.0, True), "NMS 4": (4.0, False), "fill": (0.0, True), "raw": (0.0, False)}
LABELS = {"project": (0.05, True), "standard": (0.10, False)}   # (depth tolerance, occluded unmatched)
RULES = ("a_only", "either")
METHODS = ("mutual NN", "FLANN ratio 0.7", "model", "model prior=None")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", default="pretrained")
    ap.add_argument("--data-root", default=str(ROOT.parent / "shared" / "data" / "tum_fr1_rpy_full"))
    ap.add_argument("--test-frames", default="450:540", help="START:END frames of the sequence to score")
    ap.add_argument("--pairs", choices=("mined", "gaps"), default="mined")
    ap.add_argument("--max-pairs", type=int, default=200, help="mined pairs (evaluate.py's test split: 200)")
    ap.add_argument("--prior-error", default="1/1", help="ROT_DEG/TRANS_CM added to the GT pose for the model")
    ap.add_argument("--keypoints", type=int, default=512)
    ap.add_argument("--cache-dir", default="cache")
    ap.add_argument("--out", default="runs/protocol-factors")
    ap.add_argument("--limit", type=int, default=None, help="at most this many pairs (a quick check)")
    return ap.parse_args(argv)


def pair_list(seq, args, base_feats: FeatureCache):
    """[(i, j, T_gt)] with the GT refined as evaluate.py refines it (on training's keypoints)."""
    a, b = (int(x) for x in args.test_frames.split(":"))
    if args.pairs == "mined":
        pcfg = PairConfig(max_gap=10, max_pairs=args.max_pairs, motion="perturbed", frames=((a, b),), refine_gt=True)
        return [(r.i, r.j, r.T_gt) for r in mine_pairs(seq, "tum", base_feats, pcfg, Path(args.cache_dir))]
    out = []
    for k in (1, 3, 5, 10):
        starts = [i for i in range(a, b - k) if seq.frames[i].pose is not None and seq.frames[i + k].pose is not None]
        for i in sorted(set(np.linspace(0, len(starts) - 1, min(40, len(starts))).round().astype(int))):
            i = starts[i]
            T = gt_relative_pose(seq, i, i + k)
            (fa, za), (fb, _) = base_feats.get(seq, i), base_feats.get(seq, i + k)
            ref = groundtruth.refine_relative_pose(fa.kpts, za, fb.kpts,
                                                   baselines.mutual_nearest_neighbour(fa.desc, fb.desc), seq.K, seq.K, T)
            out.append((i, i + k, ref.T_01 if ref.accepted else T))
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    rot, cm = (float(x) for x in args.prior_error.split("/"))
    seq = read_tum(Path(args.data_root))[0]
    params = jaxglue.load(args.ckpt)
    thr = params.config.match_threshold
    caches = {k: FeatureCache(Path(args.cache_dir), "tum", FeatureConfig(max_keypoints=args.keypoints, nms_radius=n,
                                                                         fill_random=f))
              for k, (n, f) in KEYPOINTS.items()}
    pairs = pair_list(seq, args, caches["NMS 4 + fill"])
    if args.limit:
        pairs = pairs[:: max(1, len(pairs) // args.limit)][: args.limit]
    print(f"{len(pairs)} pairs ({args.pairs}) of {seq.name} frames {args.test_frames}; model {args.ckpt} at its "
          f"threshold {thr:g}, prior GT + {rot:g} deg / {cm:g} cm; CPU {cpu_info().describe()}", flush=True)
    K, size = seq.K.astype(np.float32), seq.image_size
    counts = {(kp, lb, ru, m): MatchCounts(0, 0, 0) for kp in KEYPOINTS for lb in LABELS for ru in RULES for m in METHODS}
    epi = {(kp, m): np.zeros(2) for kp in KEYPOINTS for m in METHODS}
    nmatch = {(kp, m): 0 for kp in KEYPOINTS for m in METHODS}
    t0 = time.perf_counter()
    for n, (i, j, T) in enumerate(pairs):
        d0, d1 = seq.depth(i), seq.depth(j)
        T_prior = pose_with_error(T, rot, cm / 100, np.random.default_rng([0, i, j])).astype(np.float32)
        for kp, cache in caches.items():
            (fa, za), (fb, zb) = cache.get(seq, i), cache.get(seq, j)
            prior = prior_from_keypoint_depth(fa.kpts, za, fb.kpts, zb, K, K, T_prior, size, size)
            run = dict(kpts=(fa.kpts, fb.kpts), desc=(fa.desc, fb.desc), image_size=size, scores=(fa.scores, fb.scores))
            preds = {"mutual NN": baselines.mutual_nearest_neighbour(fa.desc, fb.desc),
                     "FLANN ratio 0.7": baselines.flann_ratio_match(fa.desc, fb.desc, 0.7, seed=0),
                     "model": np.asarray(jaxglue.match(params, run["kpts"], run["desc"], prior, image_size=size,
                                                       scores=run["scores"]).matches0),
                     "model prior=None": np.asarray(jaxglue.match(params, run["kpts"], run["desc"], None,
                                                                  image_size=size, scores=run["scores"]).matches0)}
            for m, m0 in preds.items():
                epi[kp, m] += epipolar_correct(m0, fa.kpts, fb.kpts, seq.K, seq.K, T)
                nmatch[kp, m] += int(np.sum(m0 >= 0))
            for lb, (tol, occ) in LABELS.items():
                gt = groundtruth.gt_from_depth(fa.kpts, fb.kpts, d0, d1, seq.K, seq.K, T, max_rel_depth_error=tol,
                                               occluded_unmatched=occ)
                for ru, (m, m0) in itertools.product(RULES, preds.items()):
                    counts[kp, lb, ru, m] += match_counts(m0, gt.matches0, gt_matches1=gt.matches1, ignore=ru)
        if (n + 1) % 20 == 0:
            print(f"  {n + 1}/{len(pairs)} pairs, {time.perf_counter() - t0:.0f} s", flush=True)
    report = tables(counts, epi, nmatch, len(pairs))
    header = (f"{len(pairs)} TUM fr1/rpy pairs ({args.pairs}: " + ("evaluate.py's mined test pairs" if args.pairs == "mined"
              else "gaps 1/3/5/10, 40 per gap") + f", frames {args.test_frames}, GT refined), SIFT top-{args.keypoints}; "
              f"{args.ckpt} at its threshold {thr:g} with the GT pose + exactly {rot:g} deg / {cm:g} cm; "
              f"CPU {cpu_info().describe()}\n\n")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "factors.md").write_text(header + report)
    (out / "factors.json").write_text(json.dumps({"args": vars(args), "pairs": [[i, j] for i, j, _ in pairs],
                                                  "counts": {"|".join(k): list(v) for k, v in counts.items()},
                                                  "epipolar": {"|".join(k): v.tolist() for k, v in epi.items()}}, indent=1))
    print(header + report)
    return 0


def tables(counts, epi, nmatch, n_pairs) -> str:
    def row(name, kp, lb, ru):
        c = {m: counts[kp, lb, ru, m] for m in METHODS}
        mn = c["mutual NN"]
        return (f"| {name} | {100 * mn.precision:.1f} / {100 * mn.recall:.1f} / {100 * mn.f1:.1f} | "
                f"{100 * c['FLANN ratio 0.7'].f1:.1f} | {100 * c['model'].precision:.1f} / {100 * c['model'].recall:.1f} / "
                f"{100 * c['model'].f1:.1f} | {100 * c['model prior=None'].f1:.1f} | "
                f"{100 * (c['model'].f1 - mn.f1):+.1f} |")

    head = ("| protocol | mutual NN P / R / F1 | FLANN F1 | model P / R / F1 | model prior=None F1 | model - MNN F1 |\n"
            "|---|---|---|---|---|---|")
    path = [("project (NMS 4 + fill, project labels, A-only rule)", "NMS 4 + fill", "project", "a_only"),
             ("+ either-side ignore rule", "NMS 4 + fill", "project", "either"),
             ("+ standard labels (10 % occlusion test, occluded near a keypoint ignored)", "NMS 4 + fill", "standard", "either"),
             ("+ no fill-in points", "NMS 4", "standard", "either"),
             ("+ no NMS = standard", "raw", "standard", "either")]
    alone = [("project", "NMS 4 + fill", "project", "a_only"),
             ("either-side ignore rule alone", "NMS 4 + fill", "project", "either"),
             ("standard labels alone", "NMS 4 + fill", "standard", "a_only"),
             ("no fill-in alone", "NMS 4", "project", "a_only"),
             ("no NMS alone (fill kept)", "fill", "project", "a_only"),
             ("raw keypoints alone (no NMS, no fill)", "raw", "project", "a_only"),
             ("standard", "raw", "standard", "either")]
    epi_rows = ["| keypoints | " + " | ".join(f"{m}: epi. P / correct per pair" for m in METHODS) + " |",
                "|---|" + "---|" * len(METHODS)]
    for kp in KEYPOINTS:
        epi_rows.append(f"| {kp} | " + " | ".join(
            f"{100 * epi[kp, m][0] / max(epi[kp, m][1], 1):.1f} / {epi[kp, m][0] / n_pairs:.0f}" for m in METHODS) + " |")
    return ("From project to standard, one factor at a time (F1 in %):\n\n" + head + "\n"
            + "\n".join(row(*p) for p in path) + "\n\nEach factor alone, from project:\n\n" + head + "\n"
            + "\n".join(row(*p) for p in alone)
            + "\n\nLabel-free (every predicted match; symmetric epipolar error < 5e-4 under the GT pose):\n\n"
            + "\n".join(epi_rows) + "\n")


if __name__ == "__main__":
    sys.exit(main())
