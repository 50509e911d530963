"""python -m jaxglue.track: track an RGB-D sequence with several matchers and compare them.

    python -m jaxglue.track --dataset tum --data-root ../shared/data/tum_fr1_rpy --step 3 \\
        --out runs/track-rpy-step3

writes the run folder of :mod:`jaxglue.track.report` (trajectories in TUM format, frames.csv,
summary.md with ATE / RPE / losses / ms per frame, trajectories.png, inliers.png).
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path


def parse_frames(text: str | None, n: int) -> tuple[int, int]:
    """'START:END' (half-open; either side may be empty) -> (start, end) within [0, n]."""
    if not text:
        return 0, n
    a, sep, b = text.partition(":")
    try:
        start, end = int(a) if a else 0, int(b) if b else n
    except ValueError:
        raise ValueError(f"--frames: expected START:END (integers), got {text!r}") from None
    if not sep or not 0 <= start < end <= n:
        raise ValueError(f"--frames: expected START:END with 0 <= START < END <= {n}, got {text!r}")
    return start, end


def build_parser() -> argparse.ArgumentParser:
    from jaxglue.track.matchers import MATCHERS
    from jaxglue.track.motion import ImuModel
    from jaxglue.track.odometry import TrackerConfig

    d = TrackerConfig()
    p = argparse.ArgumentParser(prog="python -m jaxglue.track", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", choices=("tum", "eth3d"), required=True, help="on-disk layout of --data-root")
    p.add_argument("--data-root", required=True, help="the sequence folder")
    p.add_argument("--sequence", default=None, help="which sequence under --data-root (default: the first)")
    p.add_argument("--frames", default=None, help="START:END frame range to track (default: all)")
    p.add_argument("--step", type=int, default=d.step, help="track every STEP-th frame (3 = a third of the rate)")
    p.add_argument("--matchers", default=",".join(MATCHERS), help=f"comma-separated, from {', '.join(MATCHERS)}")
    p.add_argument("--ckpt", default="pretrained", help="jaxglue model for the jaxglue matchers")
    p.add_argument("--threshold", type=float, default=None, help="jaxglue match threshold (default: the model's)")
    p.add_argument("--prior-gate", type=float, default=d.prior_gate,
                   help="leave the jaxglue matches the prior rules out (squared Mahalanobis distance above this; "
                        "with --prior-covariance; 9.21 = the 99%% chi-square gate) out of the pose step, and use "
                        "every match where that leaves the frame lost; 0 = off (default)")
    p.add_argument("--extractor", choices=("sift", "orb"), default=d.extractor)
    p.add_argument("--keypoints", type=int, default=d.keypoints)
    p.add_argument("--sift-contrast", type=float, default=d.contrast_threshold,
                   help="SIFT's contrastThreshold: lower fills blurred frames up to --keypoints and leaves the top "
                        "--keypoints of textured ones as they are (default: OpenCV's)")
    p.add_argument("--sift-fill-contrast", type=float, default=d.fill_contrast_threshold,
                   help="a frame with fewer than --keypoints SIFT keypoints at --sift-contrast is detected again at "
                        "this lower contrastThreshold (blurred frames; 0.01 is a good value); frames with enough "
                        "keep their features and cost. 0 = off (default)")
    p.add_argument("--nms-radius", type=float, default=d.nms_radius,
                   help="px; 0 = the detector's raw top-N (what the standard protocol scores and the pretrained "
                        "model was trained on; sift-prior-l2 was trained on 4)")
    p.add_argument("--motion", choices=("imu", "constant-velocity"), default=d.motion,
                   help="the tracker's motion prediction: imu = GT increment + IMU-model error (below); "
                        "constant-velocity = the last estimated motion again")
    p.add_argument("--gyro-bias-dps", type=float, default=ImuModel.gyro_bias_dps, help="residual gyro bias, deg/s")
    p.add_argument("--velocity-error", type=float, default=ImuModel.velocity_error_mps,
                   help="velocity error of the IMU increment, m/s")
    p.add_argument("--prior-covariance", action=argparse.BooleanOptionalAction, default=None,
                   help="state the IMU increment's covariance to the prior (per-keypoint widths; for models "
                        "trained with --prior-covariance); motion 'imu' only. Default: on with motion 'imu' when "
                        "--ckpt was trained with it (the shipped 'pretrained' was) and a jaxglue matcher runs")
    p.add_argument("--imu-gap", action="append", default=[], metavar="START:END",
                   help="frames without a motion prior (an IMU drop-out); repeatable")
    p.add_argument("--min-inliers", type=int, default=d.min_inliers, help="fewer PnP inliers = lost")
    p.add_argument("--keyframe-min-inliers", type=int, default=d.keyframe_min_inliers)
    p.add_argument("--no-refine", action="store_true", help="skip the motion-only LM refinement")
    p.add_argument("--bucketed", action="store_true",
                   help="pad each frame's keypoints to its own bucket (default: every frame to the bucket of "
                        "--keypoints, one shape compiled before the first frame, so no frame stalls compiling)")
    p.add_argument("--no-prediction-hypothesis", action="store_true",
                   help="PnP from RANSAC only (default: the motion prediction refined on its own inliers is one "
                        "more hypothesis, kept when it has more inliers)")
    p.add_argument("--gate-deg", type=float, default=d.gate_deg,
                   help="reject a pose further than this from the IMU prediction (0 = no gate)")
    p.add_argument("--gate-m", type=float, default=d.gate_m, help="the same for the camera centre, metres")
    p.add_argument("--one-sided", action="store_true",
                   help="PnP on matches with keyframe depth only (default: also those with depth in the new frame "
                        "only, by their projection back into the keyframe)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-evo", action="store_true", help="compute ATE / RPE with jaxglue's own code even if evo is installed")
    p.add_argument("--out", default=None, help="run folder (default: runs/track-<sequence>-<time>)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-tune-allocator", action="store_true",
                   help="keep glibc's default allocator (by default jaxglue.tune_allocator() keeps freed memory for "
                        "reuse: SIFT extraction about 1.7x faster here; timings only, the tracks are the same)")
    return p


def prior_covariance_default(flag: bool | None, motion: str, matchers: list[str], ckpt: str) -> bool:
    """--prior-covariance as given, or by default what the model was trained with: on when the
    motion model states a covariance ('imu'), a jaxglue matcher runs and `ckpt` records training
    with priors that state theirs."""
    if flag is not None:
        return flag
    from jaxglue.checkpoint import trained_with_prior_covariance
    from jaxglue.track.matchers import NEEDS_MODEL

    return motion == "imu" and any(n in NEEDS_MODEL for n in matchers) and trained_with_prior_covariance(ckpt)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except ValueError as e:   # DataError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import numpy as np

    from jaxglue.checkpoint import load
    from jaxglue.data.tum_format import read_eth3d, read_tum
    from jaxglue.precision import cpu_info
    from jaxglue.track.matchers import MATCHERS, NEEDS_MODEL, make_matcher
    from jaxglue.track.motion import ImuModel
    from jaxglue.track.odometry import FeatureStore, TrackerConfig, track
    from jaxglue.track.report import prepare_out_dir, write_run
    from jaxglue.runtime import allocator_settings, tune_allocator

    allocator = (allocator_settings() if args.no_tune_allocator else tune_allocator()).describe()

    root = Path(args.data_root)
    if not root.is_dir():
        raise ValueError(f"--data-root {root}: not a folder")
    seqs = (read_tum if args.dataset == "tum" else read_eth3d)(root)
    if args.sequence:
        seqs = [s for s in seqs if s.name == args.sequence]
        if not seqs:
            raise ValueError(f"--sequence {args.sequence}: not found under {root}")
    seq = seqs[0]
    names = [m.strip() for m in args.matchers.split(",") if m.strip()]
    bad = [m for m in names if m not in MATCHERS]
    if bad or not names:
        raise ValueError(f"--matchers: unknown {bad or names}; choose from {', '.join(MATCHERS)}")
    args.prior_covariance = prior_covariance_default(args.prior_covariance, args.motion, names, args.ckpt)
    cfg = TrackerConfig(extractor=args.extractor, keypoints=args.keypoints, nms_radius=args.nms_radius,
                        contrast_threshold=args.sift_contrast, fill_contrast_threshold=args.sift_fill_contrast,
                        motion=args.motion,
                        imu=ImuModel(gyro_bias_dps=args.gyro_bias_dps, velocity_error_mps=args.velocity_error,
                                     seed=args.seed),
                        step=args.step, min_inliers=args.min_inliers, keyframe_min_inliers=args.keyframe_min_inliers,
                        refine=not args.no_refine, prediction_hypothesis=not args.no_prediction_hypothesis,
                        two_sided=not args.one_sided, gate_deg=args.gate_deg, gate_m=args.gate_m,
                        prior_covariance=args.prior_covariance, fixed_shape=not args.bucketed,
                        prior_gate=args.prior_gate)
    if args.prior_covariance and args.motion != "imu":
        raise ValueError("--prior-covariance: only motion 'imu' states a covariance (constant-velocity gives "
                         "point priors)")
    start, end = parse_frames(args.frames, len(seq))
    frames = [k for k in range(start, end, cfg.step) if seq.frames[k].pose is not None]
    skipped = len(range(start, end, cfg.step)) - len(frames)
    if skipped:
        print(f"{seq.name}: {skipped} frame(s) without a GT pose are not tracked (the start and the metrics need "
              f"GT; so does motion 'imu')")
    gaps: set[int] = set()
    for g in args.imu_gap:
        a, b = parse_frames(g, len(seq))
        gaps.update(range(a, b))
    out = Path(args.out or f"runs/track-{seq.name}-{datetime.now():%Y%m%d-%H%M%S}")
    prepare_out_dir(out)   # refuse a foreign folder before minutes of tracking
    params = load(args.ckpt) if any(n in NEEDS_MODEL for n in names) else None
    store = FeatureStore(seq, cfg.features)
    results = {}
    for n in names:
        m = make_matcher(n, params, args.threshold)
        results[n] = track(seq, m, cfg, frames=frames, store=store, imu_gaps=gaps, progress=not args.no_progress,
                           name=n)
        r = results[n]
        print(f"{n}: {len(r.t)} frames, {r.losses} lost, mean inliers "
              f"{np.mean([x.inliers for x in r.records[1:]]):.0f}", flush=True)
    config = {"tool": "python -m jaxglue.track", "sequence": seq.name, "data_root": str(root),
              "frames": f"{start}:{end} step {cfg.step}", "frames_without_gt_skipped": skipped, "imu_gaps": sorted(gaps), "tracker": cfg.to_dict(),
              "matchers": names, "model": args.ckpt if params is not None else None,
              "cpu": cpu_info().describe(), "allocator": allocator, "argv": sys.argv}
    rows = write_run(out, seq, results, config, use_evo=False if args.no_evo else None,
                     draw_worst=lambda r, p: _draw_worst(seq, r, p))
    from jaxglue.track.report import markdown_table
    print(markdown_table(rows))
    print(f"wrote {out}")
    return 0


def _draw_worst(seq, res, path: Path) -> None:
    import numpy as np

    from jaxglue.viz import draw_matches
    w = res.worst
    if w is None:
        return
    gt = np.where(w["inlier0"], w["matches0"], -1)   # green = PnP inlier, red = outlier
    draw_matches(seq.image(w["keyframe"], gray=False), seq.image(w["frame"], gray=False), w["kpts_kf"], w["kpts"],
                 w["matches0"], gt, path,
                 title=f"{res.matcher} {w['frame']}/kf {w['keyframe']}, green = PnP inlier:")


if __name__ == "__main__":
    sys.exit(main())
