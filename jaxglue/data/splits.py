"""Which pairs a run trains, validates and tests on: :class:`DataConfig`, the dataset registry
(:data:`DATASETS`), the paper's per-dataset pair rules and :func:`build_splits`, which reads
the datasets and returns train / val / test pair sources (:class:`ConcatDataset`).

A pair source (:class:`PairSource`) is anything with ``len()``, ``example(k, n, draw=None)``
(pair k padded to n keypoints, for training) and ``eval_pair(k)`` (unpadded, for
evaluation): :class:`~jaxglue.data.pairs.PairDataset` (RGB-D sequences),
:class:`~jaxglue.data.homography.HomographyDataset`, and the two combinators here.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Protocol

import numpy as np

from jaxglue.data import motion
from jaxglue.data import synthetic as syn
from jaxglue.data.common import DataError, estimate_gravity, parse_scales, parse_size, resized, scaled
from jaxglue.data.homography import HomographyDataset, random_pairs_from_folder, read_hpatches
from jaxglue.data.interiornet import read_interiornet
from jaxglue.data.pairs import PairConfig, PairDataset, frame_splits, split_sequences
from jaxglue.data.tum_format import read_eth3d, read_tum
from jaxglue.features import FeatureConfig


class PairSource(Protocol):
    """What training and evaluation read pairs from."""

    def __len__(self) -> int: ...

    def example(self, k: int, n: int, draw: int | None = None): ...

    def eval_pair(self, k: int): ...


DATASETS = ("synthetic", "eth3d", "tum", "interiornet", "hpatches", "homography")


# DataConfig fields that only the synthetic world reads (field: its train.py flag); refused
# when --dataset has no synthetic world, dropped when a model is scored on one without it
SYNTHETIC_ONLY_FIELDS = {"synthetic_random_camera": "--synthetic-random-camera",
                         "synthetic_max_pairs": "--synthetic-max-pairs",
                         "synthetic_texture_dir": "--texture-dir",
                         "synthetic_sequences": "--synthetic-sequences",
                         "synthetic_duration_s": "--synthetic-duration"}


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Which pairs to train on. ``dataset`` may join several names with commas."""

    dataset: str = "synthetic"
    data_root: str | None = None      # comma-separated, one per dataset (synthetic: unused)
    cache_dir: str = "cache"          # generated data, features, pair lists
    keypoints: int = 512
    extractor: str = "sift"
    synthetic_sequences: int = 6
    synthetic_duration_s: float = 8.0
    synthetic_texture_dir: str | None = None  # photographs mixed into the synthetic textures
    synthetic_random_camera: bool = False     # each synthetic sequence its own camera (synthetic.draw_camera)
    synthetic_max_pairs: int | None = None    # per synthetic sequence (None: as max_pairs); sets the mix
    max_pairs: int | None = None      # per sequence; None = the paper's per-dataset value
    max_eval_pairs: int | None = None  # per sequence in val / test (None = as max_pairs)
    homography_noise_px: float = 10.0
    # training prior = GT pose + U(0, deg) rotation / U(0, cm) translation error, a new draw
    # per epoch (validation: one fixed draw); 0 and 0 = the pairs' own priors
    prior_noise_deg: float = 2.0
    prior_noise_cm: float = 4.0
    # "uniform" (above) or "loguniform": a Gaussian error of RMS logU(prior_noise_min_deg,
    # prior_noise_deg) degrees (motion.PriorError); prior_covariance: the prior also states that
    # error's covariance (per-keypoint widths, jaxglue.uncertainty), a covariance_misstated share
    # of pairs a wrong one
    prior_error: str = "uniform"
    prior_noise_min_deg: float = 0.05
    prior_covariance: bool = False
    covariance_misstated: float = 0.2
    # share of training / validation pairs without any prior (as prior=None), a new draw per
    # epoch: teaches the model to match when the IMU drops out
    prior_dropout: float = 0.0
    # one-sequence datasets (or those named here) are split by frames: "name=START:END" items
    # give the test frames, comma-separated (default: the last 20 %); see pairs.frame_splits
    test_frames: str | None = None
    guard_frames: int = 30            # frames dropped between test and the other splits
    refine_gt: bool = False           # re-estimate GT poses per pair (groundtruth.refine_relative_pose)
    # train/val labels also for keypoints without depth, from their ray segments (gt_from_depth
    # epipolar=True); the test split keeps SuperGlue's depth-only labels so numbers compare
    epipolar_labels: bool = False
    # keypoints: greedy NMS radius (px, 0 = the detector's raw top-N) and random fill-in points
    # up to exactly `keypoints` (what training uses; evaluation's "standard" protocol turns
    # both off, jaxglue.protocol)
    nms_radius: float = 4.0
    fill_random: bool = True
    # GT labels: relative depth tolerance of the occlusion test (and the overlap score), and
    # whether an occluded keypoint is UNMATCHED (True) or, near a keypoint, IGNOREd
    depth_tolerance: float = 0.05
    occluded_unmatched: bool = True
    # "WIDTHxHEIGHT": every RGB-D sequence as a camera of that resolution sees it (scaled,
    # centre-cropped, K adjusted; common.resized), e.g. to test a model on an unseen resolution
    resize: str | None = None
    # "F1,F2,...": the training split also sees every RGB-D sequence as cameras with these
    # scale factors (e.g. "0.5,2": half and twice the pixels along each side; common.scaled),
    # each with its own features and labels on the native pairs, so the model learns more than one
    # resolution's keypoint density and pixel tolerance; validation and test stay native. Not the
    # synthetic world with synthetic_random_camera, whose cameras already vary
    train_scales: str | None = None
    seed: int = 0

    def __post_init__(self):
        names = [x.strip() for x in str(self.dataset).split(",")]
        bad = [x for x in names if x not in DATASETS]
        if not isinstance(self.dataset, str) or bad:
            raise ValueError(f"DataConfig.dataset (--dataset): unknown dataset {bad[0] if bad else self.dataset!r}; "
                             f"expected one of {', '.join(DATASETS)}, or several joined by commas")
        if "synthetic" not in names:
            for field, flag in SYNTHETIC_ONLY_FIELDS.items():
                if getattr(self, field) != DataConfig.__dataclass_fields__[field].default:
                    raise ValueError(f"DataConfig.{field} ({flag}): sets the synthetic world, which "
                                     f"--dataset {self.dataset} does not include (join it: --dataset ...,synthetic)")
        if self.resize is not None:
            parse_size(self.resize, "DataConfig.resize (--resize)")
        if self.train_scales is not None:
            parse_scales(self.train_scales, "DataConfig.train_scales (--train-scales)")
            if self.resize is not None:
                raise ValueError("DataConfig.train_scales (--train-scales): scales a native camera; "
                                 "not together with DataConfig.resize (--resize)")
        if self.extractor not in ("sift", "orb"):
            raise ValueError(f"DataConfig.extractor (--extractor): expected 'sift' or 'orb', got {self.extractor!r}")
        for field, flag, lo in (("keypoints", "--keypoints", 1), ("synthetic_sequences", "--synthetic-sequences", 1),
                                ("max_pairs", "--max-pairs", 1), ("max_eval_pairs", "--max-eval-pairs", 1),
                                ("synthetic_max_pairs", "--synthetic-max-pairs", 1),
                                ("seed", "--seed", 0)):
            v = getattr(self, field)
            if v is None and "max_" in field:
                continue
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"DataConfig.{field} ({flag}): expected an int >= {lo}, got {v!r}")
        for field, flag in (("synthetic_duration_s", "--synthetic-duration"), ("homography_noise_px", "homography_noise_px"),
                            ("prior_noise_deg", "--prior-noise-deg"), ("prior_noise_cm", "--prior-noise-cm")):
            v = getattr(self, field)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (field == "synthetic_duration_s" and v == 0):
                raise ValueError(f"DataConfig.{field} ({flag}): expected a finite number "
                                 f"{'> 0' if field == 'synthetic_duration_s' else '>= 0'}, got {v!r}")
        if self.prior_noise_deg < 0 or self.prior_noise_cm < 0:
            raise ValueError("DataConfig.prior_noise_deg / prior_noise_cm: expected >= 0")
        if (not isinstance(self.prior_dropout, (int, float)) or isinstance(self.prior_dropout, bool)
                or not 0.0 <= self.prior_dropout < 1.0):
            raise ValueError(f"DataConfig.prior_dropout (--prior-dropout): expected a share in [0, 1), "
                             f"got {self.prior_dropout!r}")
        if not isinstance(self.epipolar_labels, bool):
            raise ValueError(f"DataConfig.epipolar_labels (--epipolar-labels): expected True or False, "
                             f"got {self.epipolar_labels!r}")
        for field in ("fill_random", "occluded_unmatched", "synthetic_random_camera"):
            if not isinstance(getattr(self, field), bool):
                raise ValueError(f"DataConfig.{field}: expected True or False, got {getattr(self, field)!r}")
        for field, ok, what in (("nms_radius", lambda v: v >= 0, ">= 0 pixels"),
                                ("depth_tolerance", lambda v: 0 < v < 1, "a relative tolerance in (0, 1)")):
            v = getattr(self, field)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not ok(v):
                raise ValueError(f"DataConfig.{field}: expected {what}, got {v!r}")
        if self.guard_frames < 0:
            raise ValueError(f"DataConfig.guard_frames: expected >= 0, got {self.guard_frames}")
        parse_test_frames(self.test_frames)
        if self.prior_error not in ("uniform", "loguniform"):
            raise ValueError(f"DataConfig.prior_error (--prior-error): expected 'uniform' or 'loguniform', "
                             f"got {self.prior_error!r}")
        if self.prior_covariance and self.prior_error != "loguniform":
            raise ValueError("DataConfig.prior_covariance (--prior-covariance): needs --prior-error loguniform")
        if self.prior_error == "loguniform" and not 0 < self.prior_noise_min_deg <= self.prior_noise_deg:
            raise ValueError(f"DataConfig.prior_noise_min_deg (--prior-noise-min-deg): expected 0 < min <= "
                             f"--prior-noise-deg = {self.prior_noise_deg}, got {self.prior_noise_min_deg!r}")
        if not 0.0 <= self.covariance_misstated <= 1.0:
            raise ValueError(f"DataConfig.covariance_misstated (--covariance-misstated): expected a share in "
                             f"[0, 1], got {self.covariance_misstated!r}")

    @property
    def prior_noise(self) -> "motion.PriorError | None":
        """The training prior's error model, or None (the pairs' own priors)."""
        if self.prior_noise_deg == 0 and self.prior_noise_cm == 0:
            return None
        return motion.PriorError(self.prior_noise_deg, self.prior_noise_cm / 100.0, self.prior_error,
                                 self.prior_noise_min_deg, self.prior_covariance, self.covariance_misstated)


def parse_test_frames(text: str | None) -> dict[str, tuple[int, int]]:
    """ "tum=450:540,eth3d=300:373" -> {"tum": (450, 540), ...} (half-open frame ranges)."""
    out: dict[str, tuple[int, int]] = {}
    for item in (x.strip() for x in (text or "").split(",")):
        if not item:
            continue
        try:
            name, rng = item.split("=")
            a, b = (int(v) for v in rng.split(":"))
        except ValueError:
            raise ValueError(f"--test-frames: expected NAME=START:END items (e.g. 'tum=450:540'), got {item!r}") from None
        if name not in DATASETS or not 0 <= a < b:
            raise ValueError(f"--test-frames: {item!r}: expected a dataset name of {DATASETS} and 0 <= START < END")
        out[name] = (a, b)
    return out


def _default_pairs(name: str, seq) -> dict:
    # the paper's per-dataset rules; sequences without IMU use the perturbed-GT protocol
    gap, pairs = {"eth3d": (8, 200), "tum": (10, 300), "interiornet": (10, 300)}.get(name, (10, 300))
    motion = "imu" if (seq.imu is not None and seq.gravity_world is not None) else "perturbed"
    return dict(max_gap=gap, max_pairs=pairs, motion=motion)


class ConcatDataset:
    """Several datasets behind one example(k, n) index."""

    def __init__(self, parts: list):
        # frames that could not be read while selecting pairs: (name, reason)
        self.failures = [f for p in parts for f in getattr(p, "failures", [])]
        self.parts = [p for p in parts if len(p)]
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _locate(self, k: int):
        i = int(np.searchsorted(self.offsets, k, side="right") - 1)
        return self.parts[i], k - int(self.offsets[i])

    def example(self, k: int, n: int, draw: int | None = None):
        part, kk = self._locate(k)
        return part.example(kk, n, draw=draw)

    def eval_pair(self, k: int):
        part, kk = self._locate(k)
        return part.eval_pair(kk)

    def subset(self, count: int, seed: int = 0) -> "Subset":
        idx = np.random.default_rng(seed).permutation(len(self))[:count]
        return Subset(self, np.sort(idx))


class Subset:
    def __init__(self, base, idx):
        self.base, self.idx = base, idx

    def __len__(self) -> int:
        return len(self.idx)

    def example(self, k: int, n: int, draw: int | None = None):
        return self.base.example(int(self.idx[k]), n, draw=draw)

    def eval_pair(self, k: int):
        return self.base.eval_pair(int(self.idx[k]))


def build_splits(dcfg: DataConfig, log=print, which: tuple[str, ...] = ("train", "val", "test"),
                 require_train: bool = True) -> dict[str, ConcatDataset]:
    """train / val / test datasets (split by sequence) for the names in ``dcfg.dataset``.

    Only the splits in `which` are mined (the others come back empty); an empty training
    split is a DataError when `require_train`.
    """
    names = [n.strip() for n in dcfg.dataset.split(",") if n.strip()]
    for n in names:
        if n not in DATASETS:
            raise DataError(f"--dataset: unknown dataset {n!r}; choose from {', '.join(DATASETS)}")
    roots = [r.strip() for r in dcfg.data_root.split(",")] if dcfg.data_root else []
    needs_root = [n for n in names if n != "synthetic"]
    if len(roots) != len(needs_root):
        raise DataError(f"--data-root: give one folder per non-synthetic dataset ({', '.join(needs_root) or 'none'}), "
                            f"comma-separated; got {len(roots)}")
    root_of = dict(zip(needs_root, roots))
    cache = Path(dcfg.cache_dir)
    feat = FeatureConfig(extractor=dcfg.extractor, max_keypoints=dcfg.keypoints, nms_radius=float(dcfg.nms_radius),
                         fill_random=dcfg.fill_random)
    splits: dict[str, list] = {"train": [], "val": [], "test": []}
    for name in names:
        if name in ("hpatches", "homography"):
            root = Path(root_of[name])
            pairs = read_hpatches(root) if name == "hpatches" else random_pairs_from_folder(root, seed=dcfg.seed)
            seq_names = sorted({p.name.split("/")[0] for p in pairs})
            sp = split_sequences(seq_names)
            for split, members in sp.items():
                sel = [p for p in pairs if p.name.split("/")[0] in members]
                if sel and split in which:
                    splits[split].append(HomographyDataset(sel, name, feat, cache, dcfg.homography_noise_px, dcfg.seed,
                                                             dcfg.prior_dropout if split != "test" else 0.0))
            continue
        if name == "synthetic":
            scfg = syn.SyntheticConfig(sequences=dcfg.synthetic_sequences, duration_s=dcfg.synthetic_duration_s,
                                       texture_dir=dcfg.synthetic_texture_dir,
                                       random_camera=dcfg.synthetic_random_camera, seed=dcfg.seed)
            out = cache / "synthetic" / f"seed{dcfg.seed}"
            t0 = time.perf_counter()
            paths = syn.generate(out, scfg, progress=lambda i, m: log(
                f"synthetic: rendered sequence {i + 1}/{scfg.sequences} ({m['frames']} frames, {m['render_s']:.0f} s)"))
            if time.perf_counter() - t0 > 1:
                log(f"synthetic: {scfg.sequences} sequences ready in {time.perf_counter() - t0:.0f} s under {out}")
            seqs = [s for p in paths for s in read_eth3d(p)]
        else:
            reader = {"eth3d": read_eth3d, "tum": read_tum, "interiornet": read_interiornet}[name]
            try:
                seqs = reader(Path(root_of[name]))
            except DataError as e:
                raise DataError(f"--data-root for {name}: {e}") from e
            for s in seqs:
                if s.imu is not None and s.gravity_world is None and s.gt_t is not None:
                    s.gravity_world = estimate_gravity(s)
        if dcfg.resize is not None:
            seqs = [resized(s, *parse_size(dcfg.resize)) for s in seqs]
        test_frames = parse_test_frames(dcfg.test_frames)
        by_frames = len(seqs) < 3 or name in test_frames
        sp = split_sequences([s.name for s in seqs]) if not by_frames else None
        scales = parse_scales(dcfg.train_scales) if dcfg.train_scales is not None else ()
        if name == "synthetic" and dcfg.synthetic_random_camera:
            scales = ()  # its cameras already span 320x240-1280x720 (2x of 1280x720 would be 2560x1440)
        for s in seqs:
            base = _default_pairs(name, s)
            if dcfg.max_pairs is not None:
                base["max_pairs"] = dcfg.max_pairs
            if name == "synthetic" and dcfg.synthetic_max_pairs is not None:
                base["max_pairs"] = dcfg.synthetic_max_pairs
            if by_frames:
                ranges = frame_splits(len(s), test_frames.get(name), guard=dcfg.guard_frames, val_guard=base["max_gap"])
            for split in which:
                kw = dict(base)
                if split != "train" and dcfg.max_eval_pairs is not None:
                    kw["max_pairs"] = min(kw["max_pairs"], dcfg.max_eval_pairs)
                if by_frames:
                    if not ranges[split]:
                        continue
                    kw["frames"] = ranges[split]
                elif s.name not in sp[split]:
                    continue
                noise = dcfg.prior_noise if split != "test" else None
                drop = dcfg.prior_dropout if split != "test" else 0.0
                pcfg = PairConfig(seed=dcfg.seed, refine_gt=dcfg.refine_gt,
                                  epipolar_labels=dcfg.epipolar_labels and split != "test",
                                  max_rel_depth_error=float(dcfg.depth_tolerance),
                                  occluded_unmatched=dcfg.occluded_unmatched, **kw)
                for cam in [s] + ([scaled(s, f) for f in scales] if split == "train" else []):
                    t0 = time.perf_counter()
                    ds = PairDataset([cam], name, feat, pcfg, cache, prior_noise=noise, prior_dropout=drop)
                    if time.perf_counter() - t0 > 2 or by_frames:
                        where = f" (frames {', '.join(f'{a}-{b - 1}' for a, b in kw['frames'])})" if by_frames else ""
                        log(f"{name}/{cam.name}: {len(ds)} {split} pairs{where} ({time.perf_counter() - t0:.0f} s)")
                    splits[split].append(ds)
    out = {k: ConcatDataset(v) for k, v in splits.items()}
    if require_train and len(out["train"]) == 0:
        raise DataError(f"no training pairs passed the filters for {dcfg.dataset} "
                            f"(overlap >= 0.3, >= 50 GT matches, initial pose within 0.1 m / 8 deg)")
    return out
