"""Train a jaxglue matcher: ``python train.py [--dataset synthetic] [options]``.

With no options it trains the paper's model (2 layers, probabilistic prior, projection loss)
on jaxglue's embedded synthetic RGB-D + IMU world, generated on first use into --cache-dir,
within a 10-minute training budget so that the whole run fits 20 minutes on a 2-core CPU.
"""

from __future__ import annotations

import signal
import sys


def _interrupted(signum, frame):
    # outside the training loop (which saves first on Ctrl-C / SIGTERM) nothing is half-written:
    # every save is atomic, so one line and the shell's code for SIGINT is all there is to say
    import os
    import threading

    print("interrupted (Ctrl-C) outside the training loop; every file on disk is complete", file=sys.stderr,
          flush=True)
    # the SystemExit below ends the run normally, unless the signal landed where Python ignores
    # exceptions (a garbage-collector callback of JAX's, say): then the timer ends it 2 s later,
    # and the hook keeps Python's "Exception ignored" report of that SystemExit off the screen
    threading.Timer(2.0, os._exit, (130,)).start()
    default_hook = sys.unraisablehook
    sys.unraisablehook = lambda u: None if isinstance(u.exc_value, SystemExit) else default_hook(u)
    sys.exit(130)


if __name__ == "__main__":  # before the imports below, which take seconds: Ctrl-C there exits cleanly too
    signal.signal(signal.SIGINT, _interrupted)

import argparse  # noqa: E402
from datetime import datetime  # noqa: E402
from pathlib import Path  # noqa: E402

# the defaults below are the config dataclasses' own (one source of truth)
from jaxglue.data.splits import DataConfig  # noqa: E402
from jaxglue.model import MatcherConfig  # noqa: E402
from jaxglue.precision import CONFIG_DTYPES  # noqa: E402
from jaxglue.training import TrainConfig, TrainingError, train  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Train a jaxglue matcher (IMU/odometry prior + attentional GNN).",
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d = ap.add_argument_group("data")
    d.add_argument("--dataset", default=DataConfig.dataset,
                   help="synthetic | eth3d | tum | interiornet | hpatches | homography, or several joined by commas")
    d.add_argument("--data-root", default=None, help="dataset folder(s), comma-separated, one per non-synthetic dataset")
    d.add_argument("--cache-dir", default=DataConfig.cache_dir, help="generated data, features and pair lists")
    d.add_argument("--keypoints", type=int, default=DataConfig.keypoints,
                   help="keypoints per image (the detector's strongest; random fill-in when fewer and --fill)")
    d.add_argument("--extractor", choices=("sift", "orb"), default=DataConfig.extractor)
    d.add_argument("--nms-radius", type=float, default=DataConfig.nms_radius,
                   help="greedy NMS radius in px over the detections; 0 = the detector's raw top-N as users pass "
                        "them (duplicate positions with other orientations kept; the standard protocol's keypoints)")
    d.add_argument("--fill", action=argparse.BooleanOptionalAction, default=DataConfig.fill_random,
                   help="fill images with fewer detections up to --keypoints with random points (--no-fill: pad "
                        "with masked rows instead, as jaxglue.match does)")
    d.add_argument("--train-scales", default=None, metavar="F1,F2",
                   help="the training split also sees every RGB-D sequence as cameras with these scale factors "
                        "(e.g. 0.5,2: half and twice the pixels per side; K adjusted, own features and labels on "
                        "the native pairs), so the model meets more than one resolution; validation and test stay native")
    d.add_argument("--max-pairs", type=int, default=None, help="pairs per sequence (default: the paper's per dataset)")
    d.add_argument("--max-eval-pairs", type=int, default=None,
                   help="pairs per sequence in the validation and test splits (default: as --max-pairs)")
    d.add_argument("--synthetic-sequences", type=int, default=DataConfig.synthetic_sequences)
    d.add_argument("--synthetic-duration", type=float, default=DataConfig.synthetic_duration_s, help="seconds per synthetic sequence")
    d.add_argument("--texture-dir", default=None,
                   help="folder of photographs mixed into the synthetic world's textures (read offline)")
    d.add_argument("--synthetic-random-camera", action="store_true",
                   help="each synthetic sequence its own camera: 320x240 to 1280x720, horizontal field of view "
                        "50-95 deg, principal point off-centre (jaxglue.data.synthetic.draw_camera)")
    d.add_argument("--synthetic-max-pairs", type=int, default=None,
                   help="pairs per synthetic sequence (default: as --max-pairs); sets the share of synthetic "
                        "pairs when --dataset joins synthetic with real data")
    d.add_argument("--prior-noise-deg", type=float, default=DataConfig.prior_noise_deg,
                   help="training prior = GT pose + U(0, this) degrees of rotation error (new draw every epoch)")
    d.add_argument("--prior-noise-cm", type=float, default=DataConfig.prior_noise_cm,
                   help="... + U(0, this) cm of translation error; 0 and 0 = the pairs' own (IMU / perturbed) priors")
    d.add_argument("--prior-error", choices=("uniform", "loguniform"), default=DataConfig.prior_error,
                   help="uniform: the errors above; loguniform: a Gaussian error of RMS logU(--prior-noise-min-deg, "
                        "--prior-noise-deg) degrees and (cm/deg of the two maxima) x logU(0.5, 2) translation")
    d.add_argument("--prior-noise-min-deg", type=float, default=DataConfig.prior_noise_min_deg,
                   help="smallest RMS rotation error of --prior-error loguniform")
    d.add_argument("--prior-covariance", action="store_true",
                   help="priors also state the drawn error's covariance (per-keypoint widths; needs --prior-error "
                        "loguniform): the model learns to trust a precise prior and discount a poor one")
    d.add_argument("--covariance-misstated", type=float, default=DataConfig.covariance_misstated,
                   help="share of --prior-covariance pairs that state a covariance off by x1/16..x4 in variance")
    d.add_argument("--prior-dropout", type=float, default=DataConfig.prior_dropout,
                   help="share of training/validation pairs given without any prior (= prior=None), a new draw "
                        "every epoch, so the model also matches when the IMU drops out (e.g. 0.25)")
    d.add_argument("--test-frames", default=None,
                   help="test frames of one-sequence datasets, NAME=START:END items (e.g. 'tum=450:540'); "
                        "default: the last 20 %% of the frames")
    d.add_argument("--guard-frames", type=int, default=DataConfig.guard_frames, help="frames dropped between test and train/val frames")
    d.add_argument("--epipolar-labels", action="store_true",
                   help="also label keypoints without depth from their ray segments under the GT pose (train / "
                        "validation only; evaluation keeps depth-only labels)")
    d.add_argument("--refine-gt", action="store_true",
                   help="re-estimate each pair's GT pose from correspondences near the GT prediction (TUM mocap)")
    m = ap.add_argument_group("model")
    m.add_argument("--prior", choices=("none", "direct", "probabilistic"), default=MatcherConfig.attention)
    m.add_argument("--layers", type=int, default=MatcherConfig.layers, help="each layer = one self and one cross step")
    m.add_argument("--heads", type=int, default=None, help="attention heads (default: 1 with a prior, 4 without)")
    m.add_argument("--model-dim", type=int, default=MatcherConfig.model_dim)
    m.add_argument("--keypoint-encoder", action=argparse.BooleanOptionalAction, default=MatcherConfig.keypoint_encoder)
    m.add_argument("--keypoint-scores", choices=("ignored", "detector"), default=MatcherConfig.keypoint_scores,
                   help="the encoder's score input: ignored (always 1; any detector works) or the detector's "
                        "scores (then jaxglue.match requires scores=)")
    m.add_argument("--sinkhorn-iterations", type=int, default=MatcherConfig.sinkhorn_iterations)
    m.add_argument("--compute-dtype", choices=CONFIG_DTYPES, default=MatcherConfig.compute_dtype,
                   help="matrix-product dtype: bfloat16 = mixed precision (float32 weights, bf16 products "
                        "on the CPU's AMX/AVX512-BF16 units, ~2x faster there); auto = bfloat16 where the "
                        "CPU has those units, else float32; see docs/speed.md)")
    m.add_argument("--assignment-prior", action="store_true",
                   help="the prior also enters the assignment scores (a robust log-likelihood with trainable "
                        "weight and dof, see jaxglue.prior.assignment_log_prior), not only attention")
    m.add_argument("--descriptor-skip", action="store_true",
                   help="the descriptors' cosine similarity also enters the assignment scores (a * (cos - 1), "
                        "a trainable): the GNN learns a residual on descriptor matching")
    m.add_argument("--sigma-init", type=float, default=MatcherConfig.sigma_init,
                   help="initial prior width sigma (normalised units; 10 px in 640 px is d2 = 2.4e-4)")
    t = ap.add_argument_group("training")
    t.add_argument("--loss", choices=("projection", "matching"), default=TrainConfig.loss)
    t.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    t.add_argument("--lr", type=float, default=TrainConfig.lr, help="Adam learning rate")
    t.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    t.add_argument("--patience", type=int, default=TrainConfig.patience, help="early stop after this many epochs without val improvement")
    t.add_argument("--max-minutes", type=float, default=None,
                   help="training-loop budget (default: 10 for --dataset synthetic, unlimited otherwise)")
    t.add_argument("--max-steps", type=int, default=None, help="train exactly this many steps in all (0 = none)")
    t.add_argument("--save-every-minutes", type=float, default=TrainConfig.save_every_minutes,
                   help="also save the training state inside epochs this often (0 = only at epoch ends). "
                        "What a kill loses: the steps since the last save (up to this many minutes); an "
                        "epoch's validation and best/ / latest/ models are written only at its end, so a "
                        "kill mid-epoch resumes from the last save and validates when the epoch ends. "
                        "Ctrl-C or SIGTERM saves first and loses nothing")
    t.add_argument("--save-every-steps", type=int, default=TrainConfig.save_every_steps, help="... or every this many steps (0 = off)")
    t.add_argument("--val-pairs", type=int, default=TrainConfig.val_pairs, help="validation pairs evaluated per epoch")
    t.add_argument("--sigma-lr-multiplier", type=float, default=TrainConfig.sigma_lr_multiplier,
                   help="learning-rate factor for the prior widths log(sigma)")
    t.add_argument("--seed", type=int, default=TrainConfig.seed)
    r = ap.add_argument_group("run")
    r.add_argument("--workdir", default=None, help="run folder (default: runs/<dataset>-<time>)")
    r.add_argument("--resume", action="store_true", help="continue the run in --workdir exactly")
    r.add_argument("--retest", action="store_true",
                   help="with --resume of a finished run (nothing left to train): run its test split again "
                        "(default: keep test.json)")
    r.add_argument("--init", default=None, help="start from a jaxglue checkpoint (e.g. converted SuperGlue weights)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    h = ap.add_argument_group("multi-host (one process per host; see docs/training.md 'Training on several hosts')")
    h.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize (cluster auto-detection, or the three flags below)")
    h.add_argument("--coordinator", default=None, help="host:port of process 0")
    h.add_argument("--num-processes", type=int, default=None)
    h.add_argument("--process-id", type=int, default=None)
    return ap.parse_args(argv)


def init_distributed(args) -> None:
    """jax.distributed.initialize before any other JAX call; every process runs the same command."""
    import jax

    given = [args.coordinator, args.num_processes, args.process_id]
    if any(g is not None for g in given) and not all(g is not None for g in given):
        raise ValueError("--coordinator, --num-processes and --process-id: give all three, or none (auto-detect)")
    jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                               process_id=args.process_id)


def main(argv=None) -> int:
    args = parse_args(argv)
    # SIFT's pyramid reused frame to frame instead of faulted in again (speed only; jaxglue.runtime)
    from jaxglue.runtime import tune_allocator
    tune_allocator()

    if args.resume and not args.workdir:
        print("error: --resume needs --workdir", file=sys.stderr)
        return 2
    if args.distributed and not args.workdir:
        print("error: --distributed needs --workdir (the same folder for every process)", file=sys.stderr)
        return 2
    try:
        if args.distributed:
            init_distributed(args)
        descriptor_dim = {"sift": 128, "orb": 256}[args.extractor]
        mcfg = MatcherConfig(descriptor_dim=descriptor_dim, model_dim=args.model_dim, layers=args.layers,
                             heads=args.heads or (1 if args.prior != "none" else 4), attention=args.prior,
                             keypoint_encoder=args.keypoint_encoder, keypoint_scores=args.keypoint_scores,
                             sinkhorn_iterations=args.sinkhorn_iterations,
                             sigma_init=args.sigma_init, compute_dtype=args.compute_dtype,
                             assignment_prior=args.assignment_prior, descriptor_skip=args.descriptor_skip)
        dcfg = DataConfig(dataset=args.dataset, data_root=args.data_root, cache_dir=args.cache_dir,
                          keypoints=args.keypoints, extractor=args.extractor, max_pairs=args.max_pairs,
                          nms_radius=args.nms_radius, fill_random=args.fill,
                          max_eval_pairs=args.max_eval_pairs,
                          synthetic_sequences=args.synthetic_sequences, synthetic_duration_s=args.synthetic_duration,
                          synthetic_texture_dir=args.texture_dir,
                          synthetic_random_camera=args.synthetic_random_camera,
                          synthetic_max_pairs=args.synthetic_max_pairs, prior_noise_deg=args.prior_noise_deg,
                          prior_noise_cm=args.prior_noise_cm, prior_error=args.prior_error,
                          prior_noise_min_deg=args.prior_noise_min_deg, prior_covariance=args.prior_covariance,
                          covariance_misstated=args.covariance_misstated,
                          prior_dropout=args.prior_dropout, test_frames=args.test_frames,
                          guard_frames=args.guard_frames, refine_gt=args.refine_gt,
                          epipolar_labels=args.epipolar_labels, train_scales=args.train_scales, seed=args.seed)
        budget = args.max_minutes if args.max_minutes is not None else (10.0 if args.dataset == "synthetic" else None)
        tcfg = TrainConfig(loss=args.loss, lr=args.lr, batch_size=args.batch_size, epochs=args.epochs,
                           patience=args.patience, max_minutes=budget, max_steps=args.max_steps,
                           val_pairs=args.val_pairs, seed=args.seed, sigma_lr_multiplier=args.sigma_lr_multiplier,
                           save_every_minutes=args.save_every_minutes, save_every_steps=args.save_every_steps)
        workdir = Path(args.workdir or f"runs/{args.dataset.replace(',', '+')}-{datetime.now():%Y%m%d-%H%M%S}")
        train(mcfg, dcfg, tcfg, workdir, resume=args.resume, init_from=args.init, progress=not args.no_progress,
              retest=args.retest)
    except (TrainingError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
