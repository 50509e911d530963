"""Training/evaluation pairs: the paper's selection rules, overlap score, caches and batches.

Selection (per sequence, ``PairConfig``): frames i < j with j - i <= max_gap, both inside
``frames`` (half-open index ranges; None = all: how one sequence is split into train / val /
test by frames, see :func:`frame_splits`); overlap >= 0.3;
at least 50 GT matches (3 px); the initial motion estimate (IMU or perturbed GT) within
0.1 m and 8 degrees of the truth; at most ``max_pairs`` pairs, drawn in a seeded random order
of the candidates so that long sequences need not be scanned completely. A resized camera
(``--resize``, ``--train-scales``) takes its source sequence's pairs and only relabels them
(:func:`mine_pairs`), so every resolution is scored on the same frame pairs.

Overlap of two RGB-D frames (jaxglue's definition): the fraction of A's valid-depth pixels
(on a grid of every ``overlap_step``-th pixel) that land inside B, in front of it, on valid
depth that agrees with the warped depth to ``max_rel_depth_error``; the score is the minimum
of the A->B and B->A fractions.

Features and pair lists are cached on disk under ``cache_dir`` keyed by dataset, sequence,
frame and settings, so training and evaluation never recompute them.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import queue
import threading
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import geometry, groundtruth
from jaxglue.baselines import mutual_nearest_neighbour
from jaxglue.batch import PairBatch
from jaxglue.checkpoint import write_atomic
from jaxglue.estimation import rotation_error_deg
from jaxglue.data import motion
from jaxglue.data.common import DataError, Sequence
from jaxglue.features import FeatureConfig, Features, extract
from jaxglue.padding import pad_rows
from jaxglue.prior import Prior, pad_prior, prior_from_keypoint_depth, stack_priors, with_identity_metric


@dataclasses.dataclass(frozen=True)
class PairConfig:
    max_gap: int = 10
    min_overlap: float = 0.3
    min_matches: int = 50
    max_pose_error_m: float = 0.1
    max_pose_error_deg: float = 8.0
    max_pairs: int = 300
    motion: str = "imu"          # "imu" | "perturbed" (GT + N(0, (0.01 dt)^2)) | "gt"
    imu_method: str = "sls"
    overlap_step: int = 8
    max_rel_depth_error: float = 0.05
    pos_th: float = 3.0
    neg_th: float = 5.0
    # half-open [start, end) frame-index ranges both frames of a pair must lie in (None = all)
    frames: tuple[tuple[int, int], ...] | None = None
    # re-estimate each pair's GT pose from correspondences near the GT prediction
    # (groundtruth.refine_relative_pose): for datasets whose GT is a few pixels off (TUM mocap)
    refine_gt: bool = False
    # also label keypoints without depth from their ray segments (groundtruth.gt_from_depth)
    epipolar_labels: bool = False
    # an occluded keypoint is UNMATCHED (True) or, near a keypoint, IGNOREd (False: the
    # standard evaluation protocol, jaxglue.protocol); see groundtruth.gt_from_depth
    occluded_unmatched: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.frames is not None:
            fr = tuple((int(a), int(b)) for a, b in self.frames)
            if any(a < 0 or b <= a for a, b in fr):
                raise ValueError(f"PairConfig.frames: expected half-open [start, end) ranges with 0 <= start < end, "
                                 f"got {self.frames!r}")
            object.__setattr__(self, "frames", fr)

    def allows(self, i: int) -> bool:
        """Whether frame index i may be used."""
        return self.frames is None or any(a <= i < b for a, b in self.frames)

    def key(self) -> str:
        d = dataclasses.asdict(self)
        for f in _ADDED_LATER:  # hashed only when set, so the caches written before them stay valid
            if d[f] == _ADDED_LATER[f]:
                del d[f]
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]


class PairRecord(NamedTuple):
    """One selected pair: frames i, j of a sequence, the motion prior's T_AB and GT summary."""

    seq: str
    i: int
    j: int
    T_prior: np.ndarray     # [4, 4] initial estimate (camera i into camera j)
    T_gt: np.ndarray        # [4, 4]
    overlap: float
    num_matches: int
    err_deg: float
    err_m: float
    T_gt_raw: np.ndarray | None = None   # the dataset's GT when T_gt was refined, else None


# PairConfig fields added after caches existed, with the value that leaves a pair list unchanged
_ADDED_LATER = {"epipolar_labels": False, "occluded_unmatched": True}


class EvalPair(NamedTuple):
    """One evaluation pair, unpadded, with everything the metrics and baselines need.

    kind "pose" (RGB-D pairs: K0, K1 [3, 3], T_gt / T_prior [4, 4] camera 0 into camera 1,
    z0 [N_A], z1 [N_B] z-depth at the keypoints in metres, 0 = none, gap = j - i frames) or
    "homography" (H_gt / H_prior [3, 3], x_1 ~ H x_0). gt_matches0 [N_A]: j, -1 (unmatched)
    or -2 (ignored). images() loads (image0, image1) as BGR uint8 for pictures.
    """

    name: str
    kind: str
    feats0: Features
    feats1: Features
    size0: tuple[int, int]
    size1: tuple[int, int]
    gt_matches0: np.ndarray
    prior_source: str
    images: Callable[[], tuple[np.ndarray, np.ndarray]]
    gap: int | None = None
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    T_gt: np.ndarray | None = None
    T_prior: np.ndarray | None = None
    z0: np.ndarray | None = None
    z1: np.ndarray | None = None
    H_gt: np.ndarray | None = None
    H_prior: np.ndarray | None = None
    T_gt_raw: np.ndarray | None = None   # the dataset's own GT pose when T_gt was refined
    gt_matches1: np.ndarray | None = None  # B's labels (the standard protocol's ignore rule)


# ----------------------------------------------------------------------------- caches

def _atomic_save_npz(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def sequence_fingerprint(seq: Sequence) -> str:
    """A hash of what makes `seq` itself: its frames' timestamps and file names, size and K.

    Caches are keyed by the sequence's (folder) name; two datasets can both hold a sequence
    named ``rgbd_dataset`` or ``sequence_0``, and this tells them apart. Absolute paths are left
    out, so a dataset that moved keeps its cache.
    """
    h = hashlib.sha1(f"{seq.image_size} {np.round(np.asarray(seq.K, np.float64), 6).tolist()}\n".encode())
    for f in seq.frames:
        depth = Path(f.depth).name if f.depth is not None else "-"
        h.update(f"{f.timestamp:.6f} {Path(f.image).name} {depth}\n".encode())
    return h.hexdigest()[:16]


class FeatureCache:
    """Per-frame features (+ depth at the keypoints) on disk, computed once.

    Each sequence's folder holds ``sequence.json`` with :func:`sequence_fingerprint`; a folder
    written for another sequence of the same name is refused (a ``DataError``), never read.
    """

    def __init__(self, cache_dir: Path, dataset: str, cfg: FeatureConfig):
        self.dir = Path(cache_dir) / "features" / dataset / cfg.key()
        self.cfg = cfg
        self._checked: set[str] = set()

    def check_sequence(self, seq: Sequence) -> None:
        """Stamp `seq`'s cache folder with its fingerprint, or refuse one stamped by another sequence."""
        if seq.name in self._checked:
            return
        stamp = self.dir / seq.name / "sequence.json"
        fp = sequence_fingerprint(seq)
        if stamp.is_file():
            try:
                old = json.loads(stamp.read_text()).get("fingerprint")
            except (json.JSONDecodeError, AttributeError):
                old = None
            if old != fp:
                raise DataError(
                    f"cache folder {stamp.parent} holds another sequence named {seq.name!r} "
                    f"(fingerprint {old}, this one {fp}; from {seq.root}): pass another --cache-dir, "
                    f"or remove that folder and the pair lists of {seq.name!r} under its cache's pairs/")
        else:
            stamp.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(stamp, json.dumps({"name": seq.name, "fingerprint": fp, "frames": len(seq.frames),
                                            "root": str(seq.root)}))
        self._checked.add(seq.name)

    def get(self, seq: Sequence, i: int) -> tuple[Features, np.ndarray]:
        """(features, z-depth at the keypoints [N] m, 0 = none) of frame i."""
        self.check_sequence(seq)
        path = self.dir / seq.name / f"{i:06d}.npz"
        if path.is_file():
            with np.load(path) as f:
                return Features(f["kpts"], f["desc"], f["scores"], f["random"]), f["z"]
        rng = np.random.default_rng(int(hashlib.sha1(f"{seq.name}/{i}".encode()).hexdigest()[:8], 16))
        feats = extract(seq.image(i), self.cfg, rng)
        z = np.zeros(len(feats.kpts), np.float32)
        if seq.frames[i].depth is not None:
            zz, ok = geometry.sample_depth(jnp.asarray(seq.depth(i)), jnp.asarray(feats.kpts), "nearest")
            z = np.where(np.asarray(ok), np.asarray(zz), 0.0).astype(np.float32)
        _atomic_save_npz(path, kpts=feats.kpts, desc=feats.desc, scores=feats.scores, random=feats.random, z=z)
        return feats, z


def _gt_path(cache_dir: Path, dataset: str, feat: FeatureConfig, pcfg: PairConfig, seq: str) -> Path:
    return Path(cache_dir) / "pairs" / dataset / f"{feat.key()}-{pcfg.key()}" / seq


# ----------------------------------------------------------------------------- mining

def _prior_pose(seq: Sequence, i: int, j: int, T_gt: np.ndarray, cfg: PairConfig, rng) -> np.ndarray:
    if cfg.motion == "imu":
        return motion.imu_relative_pose(seq, i, j, cfg.imu_method)
    if cfg.motion == "perturbed":
        dt = seq.frames[j].timestamp - seq.frames[i].timestamp
        return motion.perturbed_relative_pose(T_gt, dt, rng)
    if cfg.motion == "gt":
        return T_gt
    raise ValueError(f"PairConfig.motion: expected 'imu', 'perturbed' or 'gt', got {cfg.motion!r}")


def _read_index(index: Path, seq_name: str) -> tuple[list[PairRecord], list[dict]]:
    """(records, failed candidates {"i", "j", "reason"}) of a cached pair list."""
    data = json.loads(index.read_text())
    rows, failed = (data, []) if isinstance(data, list) else (data["pairs"], data.get("failures", []))
    return [PairRecord(seq_name, r["i"], r["j"], np.array(r["T_prior"]), np.array(r["T_gt"]),
                       r["overlap"], r["num_matches"], r["err_deg"], r["err_m"],
                       None if r.get("T_gt_raw") is None else np.array(r["T_gt_raw"])) for r in rows], failed


def _write_index(index: Path, records: list[PairRecord], failed: list[dict]) -> None:
    index.parent.mkdir(parents=True, exist_ok=True)
    rows = [{"i": r.i, "j": r.j, "T_prior": r.T_prior.tolist(), "T_gt": r.T_gt.tolist(), "overlap": r.overlap,
             "num_matches": r.num_matches, "err_deg": r.err_deg, "err_m": r.err_m,
             "T_gt_raw": None if r.T_gt_raw is None else r.T_gt_raw.tolist()} for r in records]
    # a unique temporary per writer: processes sharing a cache may mine the same sequence
    write_atomic(index, json.dumps({"pairs": rows, "failures": failed}))


def _pairs_dir(cache_dir: Path, dataset: str, feat: FeatureConfig, pcfg: PairConfig, seq: Sequence) -> Path:
    """Where the pair list and labels of `seq` live. A resized camera's labels of its source's
    pairs go to a subfolder: an older version mined each resolution's own pairs into the
    camera's folder, and neither its list nor its labels may be read as these."""
    d = _gt_path(cache_dir, dataset, feat, pcfg, seq.name)
    return d / "native-pairs" if getattr(seq, "source", None) is not None else d


def mine_pairs(seq: Sequence, dataset: str, feats: FeatureCache, cfg: PairConfig,
               cache_dir: Path, failures: list | None = None) -> list[PairRecord]:
    """Select the pairs of one sequence (cached): see the module docstring for the rules.

    A candidate whose image or depth map cannot be read is not selected; it is appended to
    `failures` as (name, reason) (and stored with the pair list) so that evaluation counts it
    as a failed pair instead of dropping it silently.

    A resized camera (:class:`~jaxglue.data.common.ResizedSequence`: ``--resize``,
    ``--train-scales``) does not select its own pairs: it takes its source sequence's pairs
    (the same frames i, j, motion prior and GT pose, refined at the source resolution) and
    labels them with its own keypoints, depth and K at pos_th / neg_th of its own pixels. So a
    score at 1280x720 and one at the native resolution come from the same frame pairs, and a
    pixel threshold (min_matches, the refinement's acceptance) cannot shift the selection
    towards small motion at one resolution. ``overlap`` stays the source's; ``num_matches`` is
    the resized labels' count (it may fall under min_matches: the pair is kept).
    """
    records, failed = _cached_pairs(seq, dataset, feats, cfg, cache_dir)
    if failures is not None:
        failures += [(f"{seq.name}/{f['i']:06d}_{f['j']:06d}", f["reason"]) for f in failed]
    return records


def _cached_pairs(seq: Sequence, dataset: str, feats: FeatureCache, cfg: PairConfig,
                  cache_dir: Path) -> tuple[list[PairRecord], list[dict]]:
    """(records, failed candidates) of `seq`: its cached list, else selected or relabelled and cached."""
    feats.check_sequence(seq)  # the pair lists share the name-keyed layout of the features
    out_dir = _pairs_dir(cache_dir, dataset, feats.cfg, cfg, seq)
    index = out_dir / "pairs.json"
    if index.is_file():
        return _read_index(index, seq.name)
    if getattr(seq, "source", None) is not None:
        records, failed = _relabel_resized(seq, dataset, feats, cfg, cache_dir, out_dir)
    else:
        records, failed = _select(seq, feats, cfg, out_dir)
    _write_index(index, records, failed)
    return records, failed


def _select(seq: Sequence, feats: FeatureCache, cfg: PairConfig, out_dir: Path) -> tuple[list[PairRecord], list[dict]]:
    """Mine a native sequence's pairs (module docstring), saving each one's labels in `out_dir`."""
    rng = np.random.default_rng([cfg.seed, int(hashlib.sha1(seq.name.encode()).hexdigest()[:8], 16)])
    cands = [(i, j) for i in range(len(seq)) for j in range(i + 1, min(len(seq), i + cfg.max_gap + 1))
             if seq.frames[i].pose is not None and seq.frames[j].pose is not None and cfg.allows(i) and cfg.allows(j)]
    order = rng.permutation(len(cands))
    records, failed = [], []
    depth = functools.lru_cache(maxsize=64)(seq.depth)   # frames recur in many candidate pairs
    for idx in order:
        if len(records) >= cfg.max_pairs:
            break
        i, j = cands[idx]
        T_gt = T_raw = motion.gt_relative_pose(seq, i, j)
        try:
            T_prior = _prior_pose(seq, i, j, T_gt, cfg, rng)
        except (DataError, ValueError):
            continue  # e.g. no IMU coverage of this interval
        e_R = rotation_error_deg(T_prior[:3, :3], T_gt[:3, :3])  # NumPy: eager JAX costs ~40 ms per pair
        e_t = float(np.linalg.norm(T_prior[:3, 3] - T_gt[:3, 3]))
        if e_t > cfg.max_pose_error_m or e_R > cfg.max_pose_error_deg:
            continue
        try:
            ov = geometry.overlap_score(depth(i), depth(j), seq.K, seq.K, T_gt, cfg.overlap_step, cfg.max_rel_depth_error)
            if ov < cfg.min_overlap:
                continue
            (fa, za), (fb, _) = feats.get(seq, i), feats.get(seq, j)
        except DataError as e:
            failed.append({"i": i, "j": j, "reason": str(e)})
            continue
        refined = None
        if cfg.refine_gt:
            ref = groundtruth.refine_relative_pose(fa.kpts, za, fb.kpts, mutual_nearest_neighbour(fa.desc, fb.desc),
                                                   seq.K, seq.K, T_gt)
            if ref.accepted:
                T_gt, refined = ref.T_01, T_raw
        gt = _labels(seq, fa, fb, depth(i), depth(j), T_gt, cfg)
        if gt.num_matches < cfg.min_matches:
            continue
        save_gt(out_dir / f"{i:06d}_{j:06d}.npz", gt)
        records.append(PairRecord(seq.name, i, j, T_prior, T_gt, ov, gt.num_matches, e_R, e_t, refined))
    records.sort(key=lambda r: (r.i, r.j))
    return records, failed


def _labels(seq: Sequence, fa: Features, fb: Features, depth_a, depth_b, T_gt, cfg: PairConfig):
    return groundtruth.gt_from_depth(fa.kpts, fb.kpts, depth_a, depth_b, seq.K, seq.K, T_gt,
                                     cfg.pos_th, cfg.neg_th, cfg.max_rel_depth_error, epipolar=cfg.epipolar_labels,
                                     occluded_unmatched=cfg.occluded_unmatched)


def _relabel_resized(seq: Sequence, dataset: str, feats: FeatureCache, cfg: PairConfig, cache_dir: Path,
                     out_dir: Path) -> tuple[list[PairRecord], list[dict]]:
    """The source sequence's pairs, labelled at `seq`'s resolution into `out_dir` (see
    :func:`mine_pairs`); the source's failed candidates are this camera's too."""
    native, failed = _cached_pairs(seq.source, dataset, feats, cfg, cache_dir)
    failed = list(failed)
    depth = functools.lru_cache(maxsize=64)(seq.depth)
    records = []
    for r in native:
        try:
            (fa, _), (fb, _) = feats.get(seq, r.i), feats.get(seq, r.j)
            gt = _labels(seq, fa, fb, depth(r.i), depth(r.j), r.T_gt, cfg)
        except DataError as e:
            failed.append({"i": r.i, "j": r.j, "reason": str(e)})
            continue
        save_gt(out_dir / f"{r.i:06d}_{r.j:06d}.npz", gt)
        records.append(r._replace(seq=seq.name, num_matches=gt.num_matches))
    return records, failed


class PairGT(NamedTuple):
    """Compact GT: labels plus row minima and column argmins of the distance matrix, which is
    all the projection loss needs (its positives are mutual minima under a margin)."""

    matches0: np.ndarray
    matches1: np.ndarray
    row_j: np.ndarray
    row_d: np.ndarray
    col_i: np.ndarray


def compact_gt(gt: groundtruth.GroundTruth) -> PairGT:
    d = np.where(np.isfinite(gt.dist), gt.dist, np.inf)
    n, m = d.shape
    row_j = np.argmin(d, 1) if m else np.zeros(n, np.int64)
    row_d = d[np.arange(n), row_j] if m else np.full(n, np.inf)
    col_i = np.argmin(d, 0) if n else np.zeros(m, np.int64)
    return PairGT(gt.matches0.astype(np.int32), gt.matches1.astype(np.int32), row_j.astype(np.int32),
                  row_d.astype(np.float32), col_i.astype(np.int32))


def save_gt(path: Path, gt: groundtruth.GroundTruth) -> None:
    c = compact_gt(gt)
    _atomic_save_npz(path, matches0=c.matches0.astype(np.int16), matches1=c.matches1.astype(np.int16),
                     row_j=c.row_j.astype(np.int16), row_d=c.row_d, col_i=c.col_i.astype(np.int16))


def load_gt(path: Path) -> PairGT:
    with np.load(path) as f:
        return PairGT(*(f[k].astype(np.int32 if k != "row_d" else np.float32)
                        for k in ("matches0", "matches1", "row_j", "row_d", "col_i")))


def projection_dist(gt: PairGT, n: int, m: int) -> np.ndarray:
    """Dense [n, m] distance matrix holding only the mutual minima (inf elsewhere)."""
    d = np.full((n, m), np.inf, np.float32)
    k = len(gt.row_j)
    mutual = gt.col_i[gt.row_j] == np.arange(k)
    rows = np.nonzero(mutual & np.isfinite(gt.row_d))[0]
    d[rows, gt.row_j[rows]] = gt.row_d[rows]
    return d


# ----------------------------------------------------------------------------- batches

class TrainingBatch(NamedTuple):
    """What a training step consumes: the model input and the padded GT."""

    pairs: PairBatch
    gt_matches0: np.ndarray  # [B, N] int32
    gt_matches1: np.ndarray  # [B, M]
    dist: np.ndarray         # [B, N, M] float32, mutual-minimum GT distances (inf elsewhere)


class Example(NamedTuple):
    """One pair padded to n keypoints, as :func:`collate` stacks it (what ``example(k, n)``
    of a pair source returns)."""

    pair: PairBatch          # unbatched fields (kpts0 [n, 2], ..., size1 [2]); its prior is None
    prior: Prior             # padded to n (rows beyond the real keypoints are invalid)
    gt_matches0: np.ndarray  # [n] int32, j / -1 unmatched / IGNORE
    gt_matches1: np.ndarray  # [n]
    dist: np.ndarray         # [n, n] float32, mutual-minimum GT distances (inf elsewhere)


def drops_prior(share: float, seed: int, k: int, draw: int | None) -> bool:
    """Whether training example k of draw `draw` (an epoch) is given without a prior: true
    for a `share` of the examples, never without a draw (the test split, evaluation)."""
    if draw is None or share == 0.0:
        return False
    # a stream of its own: switching dropout on leaves every other draw (pose errors) as it was
    return bool(np.random.default_rng([seed, int(draw), k, 0xD20]).random() < share)


class PairDataset:
    """Selected pairs of several sequences with their cached features and GT.

    prior_noise: (max rotation deg, max translation m). When given, ``example(k, n, draw)``
    with a ``draw`` builds the prior from the GT pose plus an error of U(0, max) degrees about
    a random axis and U(0, max) metres in a random direction, drawn from (seed, draw, k):
    training sees the IMU-grade errors a real prior has (the paper's protocol only perturbs
    by 0.01 * dt, which teaches sigma a width far below a real prior's error). ``draw=None``
    (and ``prior_noise=None``) uses the pair's own prior (IMU or perturbed GT).

    prior_dropout: the share of pairs that, with a ``draw``, come without any prediction (every
    prior row invalid = ``prior=None`` at inference), drawn from (seed, draw, k) apart from the
    pose error: a model trained so still matches when the IMU drops out.
    """

    def __init__(self, sequences: list[Sequence], dataset: str, feat_cfg: FeatureConfig,
                 pair_cfg: PairConfig, cache_dir: Path, prior_noise: tuple[float, float] | None = None,
                 prior_dropout: float = 0.0):
        if not 0.0 <= prior_dropout < 1.0:
            raise ValueError(f"prior_dropout: expected a share in [0, 1), got {prior_dropout!r}")
        self.seqs = {s.name: s for s in sequences}
        self.dataset, self.pair_cfg, self.cache_dir = dataset, pair_cfg, Path(cache_dir)
        self.prior_noise, self.prior_dropout = prior_noise, float(prior_dropout)
        self.features = FeatureCache(cache_dir, dataset, feat_cfg)
        self.records: list[PairRecord] = []
        self.failures: list[tuple[str, str]] = []   # (pair name, reason): unreadable frames
        for s in sequences:
            self.records += mine_pairs(s, dataset, self.features, pair_cfg, cache_dir, self.failures)

    def __len__(self) -> int:
        return len(self.records)

    def prior_pose(self, k: int, draw: int | None) -> np.ndarray:
        """T_AB the prior of pair k is built from (see the class docstring)."""
        r = self.records[k]
        if draw is None or self.prior_noise is None:
            return r.T_prior
        return self.prior_draw(k, draw)[0]

    def prior_draw(self, k: int, draw: int | None) -> tuple[np.ndarray, np.ndarray | None]:
        """(T_AB, stated pose covariance [6, 6] or None) of pair k's prior in draw `draw`."""
        r = self.records[k]
        if draw is None or self.prior_noise is None:
            return r.T_prior, None
        rng = np.random.default_rng([self.pair_cfg.seed, int(draw), k])
        err = self.prior_noise
        if not isinstance(err, motion.PriorError):     # (max deg, max m): the uniform error
            err = motion.PriorError(*err)
        return err.draw(r.T_gt, rng)

    def drops_prior(self, k: int, draw: int | None) -> bool:
        """Whether pair k comes without a prior in draw `draw` (see ``prior_dropout``)."""
        return drops_prior(self.prior_dropout, self.pair_cfg.seed, k, draw)

    def example(self, k: int, n: int, draw: int | None = None):
        """Pair k padded to n keypoints (an :class:`Example`)."""
        r = self.records[k]
        seq = self.seqs[r.seq]
        (fa, za), (fb, zb) = self.features.get(seq, r.i), self.features.get(seq, r.j)
        gt = load_gt(_pairs_dir(self.cache_dir, self.dataset, self.features.cfg, self.pair_cfg, seq)
                     / f"{r.i:06d}_{r.j:06d}.npz")
        size = seq.image_size
        f32 = np.float32
        T, cov = self.prior_draw(k, draw)
        pr = prior_from_keypoint_depth(fa.kpts, za, fb.kpts, zb, seq.K.astype(f32), seq.K.astype(f32),
                                       T.astype(f32), size, size, pose_cov=cov)
        if self.drops_prior(k, draw):
            pr = pr.without_predictions().numpy()
        return pad_example(fa, fb, pr, gt, size, size, n)

    def eval_pair(self, k: int) -> EvalPair:
        """Pair k unpadded, for evaluation (DataError if its frames cannot be read)."""
        r = self.records[k]
        seq = self.seqs[r.seq]
        (fa, za), (fb, zb) = self.features.get(seq, r.i), self.features.get(seq, r.j)
        gt = load_gt(_pairs_dir(self.cache_dir, self.dataset, self.features.cfg, self.pair_cfg, seq)
                     / f"{r.i:06d}_{r.j:06d}.npz")
        K = np.asarray(seq.K, np.float64)
        return EvalPair(f"{r.seq}/{r.i:06d}_{r.j:06d}", "pose", fa, fb, seq.image_size, seq.image_size,
                        gt.matches0, self.pair_cfg.motion,
                        lambda: (seq.image(r.i, gray=False), seq.image(r.j, gray=False)),
                        gap=r.j - r.i, K0=K, K1=K, T_gt=r.T_gt, T_prior=r.T_prior, z0=za, z1=zb,
                        T_gt_raw=r.T_gt_raw, gt_matches1=gt.matches1)

    def batches(self, batch_size: int, n: int, shuffle: bool = True, seed: int = 0,
                drop_last: bool = True, prefetch: int = 2) -> Iterator[TrainingBatch]:
        """Padded batches (NumPy), assembled in a background thread `prefetch` batches ahead."""
        return iterate_batches(self.example, len(self), batch_size, n, shuffle, seed, drop_last, prefetch)


def collate(examples: list[Example]) -> TrainingBatch:
    """Examples of one padded size -> a TrainingBatch (a leading [B] on every array)."""
    pair = jax.tree.map(lambda *xs: np.stack(xs), *[e.pair for e in examples])
    priors = [e.prior for e in examples]
    if any(p.metric_AB is not None for p in priors):
        # covariance (or epipolar) rows beside point priors: identity metrics are the same
        # distances, and every prior of a batch then has the same fields
        priors = [with_identity_metric(p) for p in priors]
    return TrainingBatch(pair._replace(prior=stack_priors(priors)),
                         np.stack([e.gt_matches0 for e in examples]).astype(np.int32),
                         np.stack([e.gt_matches1 for e in examples]).astype(np.int32),
                         np.stack([e.dist for e in examples]))


def iterate_batches(example, count: int, batch_size: int, n: int, shuffle: bool = True, seed: int = 0,
                    drop_last: bool = True, prefetch: int = 2, part: tuple[int, int] = (0, 1),
                    draw: int | None = None, start: int = 0) -> Iterator[TrainingBatch]:
    """Batches of `example(k, n)` for k in a (seeded) order, built in a background thread.

    start: skip the first `start` batches of that order without building them (resuming
    inside an epoch).

    draw: passed on as ``example(k, n, draw=draw)`` (the prior-noise draw, e.g. the epoch)
    when not None.

    part = (index, count): yield only that contiguous share of every batch (multi-process
    training: each process loads its slice of the global batch; batch_size % count == 0).
    """
    order = np.random.default_rng(seed).permutation(count) if shuffle else np.arange(count)
    stop = len(order) - (len(order) % batch_size if drop_last else 0)
    chunks = [order[s:s + batch_size] for s in range(0, stop, batch_size)]
    p, parts = part
    if parts > 1:
        if batch_size % parts:
            raise ValueError(f"batch_size: {batch_size} is not divisible into {parts} process shares")
        per = batch_size // parts
        chunks = [c[p * per:(p + 1) * per] for c in chunks]
    chunks = chunks[start:]
    q: queue.Queue = queue.Queue(maxsize=max(prefetch, 1))
    DONE = object()

    def work():
        try:
            for idx in chunks:
                q.put(collate([example(int(k), n) if draw is None else example(int(k), n, draw=draw)
                               for k in idx]))
            q.put(DONE)
        except BaseException as e:  # noqa: BLE001 - re-raised in the consumer
            q.put(e)

    threading.Thread(target=work, daemon=True).start()
    while True:
        item = q.get()
        if item is DONE:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


def pad_example(fa: Features, fb: Features, pr: Prior, gt: PairGT, size_a, size_b, n: int) -> Example:
    """One pair padded to n keypoints (the layout `collate` stacks)."""
    na, nb = len(fa.kpts), len(fb.kpts)
    if na > n or nb > n:
        raise DataError(f"pair has {max(na, nb)} keypoints, more than the batch size {n}")

    def pad(x, value=0):
        return pad_rows(x, n, value)

    prior = pad_prior(pr, n, n)
    pair = PairBatch(pad(fa.kpts), pad(fb.kpts), pad(fa.desc), pad(fb.desc), pad(fa.scores), pad(fb.scores),
                     np.arange(n) < na, np.arange(n) < nb, np.array(size_a, np.float32), np.array(size_b, np.float32))
    dist = np.full((n, n), np.inf, np.float32)
    dist[:na, :nb] = projection_dist(gt, na, nb)
    return Example(pair, prior, pad(gt.matches0, groundtruth.IGNORE), pad(gt.matches1, groundtruth.IGNORE), dist)


def split_sequences(names: list[str], val: float = 0.15, test: float = 0.15) -> dict[str, list[str]]:
    """Deterministic split by sequence (never by frame): sorted names, test last, val before it."""
    names = sorted(names)
    n = len(names)
    n_test = max(1, int(round(test * n))) if n >= 3 else 0
    n_val = max(1, int(round(val * n))) if n >= 3 else 0
    return {"train": names[: n - n_val - n_test], "val": names[n - n_val - n_test: n - n_test],
            "test": names[n - n_test:]}


def frame_splits(n_frames: int, test: tuple[int, int] | None = None, test_fraction: float = 0.2,
                 val_fraction: float = 0.1, guard: int = 30, val_guard: int = 10
                 ) -> dict[str, tuple[tuple[int, int], ...]]:
    """Split one sequence of `n_frames` frames into train / val / test frame ranges.

    test: [start, end) frames (default: the last `test_fraction`), with `guard` frames dropped
    on both sides so that no training frame sees the test frames from nearby. val: the last
    `val_fraction` of the frames that remain, separated from train by `val_guard` frames
    (the largest frame gap, so no pair straddles them). Returns half-open ranges per split.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames: expected >= 1, got {n_frames}")
    if test is None:
        nt = max(1, int(round(test_fraction * n_frames)))
        test = (n_frames - nt, n_frames)
    t0, t1 = max(0, int(test[0])), min(n_frames, int(test[1]))
    if t1 <= t0:
        raise ValueError(f"test frames {test} lie outside the sequence's {n_frames} frames")
    rest = [(0, max(0, t0 - guard)), (min(n_frames, t1 + guard), n_frames)]
    rest = [(a, b) for a, b in rest if b > a]
    nv = int(round(val_fraction * sum(b - a for a, b in rest)))
    val: list[tuple[int, int]] = []
    train = list(rest)
    if nv > 0 and train:
        a, b = train[-1]  # the val frames come from the end of the last remaining block
        nv = min(nv, b - a)
        val = [(b - nv, b)]
        train[-1] = (a, b - nv - val_guard)
        train = [(x, y) for x, y in train if y > x]
    return {"train": tuple(train), "val": tuple(val), "test": ((t0, t1),)}
