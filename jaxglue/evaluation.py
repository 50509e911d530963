"""Evaluation of matchers on a dataset split: the library behind ``evaluate.py``.

Every method sees the same pairs and the same keypoints (the dataset's cached features):

* each checkpoint, through :func:`jaxglue.match` (compiled once per keypoint bucket; the
  first call per bucket is reported as compile time, not as matching time);
* mutual nearest neighbour, OpenCV FLANN with Lowe's ratio test, and guided matching within
  r px of the prior's predicted position (the SLAM motion-model search) for each radius.

The protocol (:mod:`jaxglue.protocol`, ``EvalConfig.protocol``) fixes the keypoints, the GT
label rules and which wrong predictions are FPs; ``standard`` is the default.

Per pair and method: TP/FP/FN against the GT labels (:mod:`jaxglue.metrics`), at the model's
confidence threshold and over a threshold sweep (the F1 curve); label-free, the share of the
predicted matches that are epipolar-correct under the GT pose (or homography-correct) and
their number; the relative pose from the
matches (RANSAC essential matrix, :mod:`jaxglue.estimation`) or the homography and its corner
error; the time. Prior-using methods are also run with the prior rebuilt from the GT pose plus
a controlled error (``prior_noise`` levels), to show how each degrades with a worse IMU.

For RGB-D pairs the results are also reported per frame gap, with a ground-truth error proxy:
the median reprojection error, under the GT pose and depth, of the mutual-NN matches that
RANSAC keeps as inliers. Keypoint noise alone gives ~0.5-1 px; a larger value means the GT
pose (or calibration) is off and the 3 px GT labels of that gap are not trustworthy.

A pair whose frames cannot be read counts as a failure for every method (pose error inf); it
is listed in the results, never dropped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from functools import partial
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from jaxglue import baselines, checkpoint, estimation, geometry, viz
from jaxglue.api import bucket_size, match
from jaxglue.data import DataError
from jaxglue.data.motion import pose_with_error
from jaxglue.data.homography import perturb_homography
from jaxglue.data.pairs import EvalPair
from jaxglue.data.splits import DATASETS, ConcatDataset, DataConfig, Subset, build_splits
from jaxglue.features import DESCRIPTOR_DIM
from jaxglue.metrics import MatchCounts, epipolar_correct, homography_correct
from jaxglue.model import MatcherParams
from jaxglue.precision import cpu_info, describe_compute_dtype, resolve_compute_dtype
from jaxglue.protocol import PROTOCOLS, Protocol, get_protocol
from jaxglue.prior import Prior, prior_from_homography, prior_from_keypoint_depth
from jaxglue.version import __version__

THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(20))   # F1-curve confidence thresholds
# confidences at which the models' relative pose is also estimated (one RANSAC each): F1 peaks
# at a higher confidence than pose accuracy does, which wants more matches
POSE_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.65, 0.7, 0.8)


class EvaluationError(RuntimeError):
    """Evaluation cannot run (the message says why and what to do)."""


class NoiseLevel(NamedTuple):
    """A prior quality: "dataset" (the pair's own prior: IMU, perturbed GT or noisy H) or the
    GT pose with exactly rot_deg of rotation and trans_cm of translation error."""

    name: str
    rot_deg: float | None = None
    trans_cm: float | None = None


def parse_noise_levels(text: str) -> list[NoiseLevel]:
    """ "dataset,0.5/1,1/2" -> levels; each item "dataset" or "ROT_DEG/TRANS_CM"."""
    out = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        if item in ("dataset", "imu"):
            out.append(NoiseLevel("dataset"))
            continue
        try:
            r, t = (float(v) for v in item.split("/"))
        except ValueError:
            raise ValueError(f"--prior-noise: expected 'dataset' or ROT_DEG/TRANS_CM items (e.g. "
                             f"'dataset,0.5/1,1/2'), got {item!r}") from None
        if r < 0 or t < 0 or not (math.isfinite(r) and math.isfinite(t)):
            raise ValueError(f"--prior-noise: levels must be non-negative numbers, got {item!r}")
        out.append(NoiseLevel(f"{r:g}deg/{t:g}cm", r, t))
    if not out:
        raise ValueError("--prior-noise: no levels given")
    return out


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    # model confidence for P/R/F1 and geometry; None = each model's own match_threshold (what
    # jaxglue.match uses by default), e.g. 0.65 for the shipped model, 0.2 for SuperGlue's
    threshold: float | None = None
    flann_ratio: float = 0.7
    guided_radii: tuple[float, ...] = (7.0, 15.0)
    guided_ratio: float = 0.9
    ransac_px: float = 1.0                 # essential matrix: 1 px / mean focal
    ransac_conf: float = 0.99999
    pose_estimator: str = "ransac"         # estimation.POSE_ESTIMATORS: SuperGlue's plain RANSAC
    homography_ransac_px: float = 3.0
    auc_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)
    homography_acc_px: tuple[float, ...] = (1.0, 3.0, 5.0)
    prior_noise: tuple[NoiseLevel, ...] = (NoiseLevel("dataset"),)
    gt_support_px: float = 1.5             # a gap's GT is "supported" below this proxy error
    viz: int = 0                           # pictures per method
    without_prior: bool = True             # also run every prior model with prior=None (own row)
    timing_pairs: int = 10                 # pairs re-timed back to back (see evaluate)
    pose_repeats: int = 1                  # pose estimates per pair and method (see evaluate)
    protocol: str = "standard"             # jaxglue.protocol.PROTOCOLS: keypoints, labels, FP rule
    seed: int = 0

    def __post_init__(self):
        def need(ok, field, flag, what):
            if not ok:
                raise ValueError(f"EvalConfig.{field} ({flag}): expected {what}, got {getattr(self, field)!r}")

        def pos(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0

        need(self.threshold is None or isinstance(self.threshold, (int, float)) and not isinstance(self.threshold, bool)
             and 0 <= self.threshold < 1, "threshold", "--threshold",
             "a match confidence in [0, 1) (matching_scores are probabilities), or None for each model's own")
        need(0 < self.flann_ratio <= 1, "flann_ratio", "flann_ratio", "a ratio in (0, 1]")
        need(0 < self.guided_ratio <= 1, "guided_ratio", "guided_ratio", "a ratio in (0, 1]")
        need(all(pos(r) for r in self.guided_radii), "guided_radii", "--guided-radius", "radii > 0 (pixels)")
        need(pos(self.ransac_px) and pos(self.homography_ransac_px), "ransac_px", "ransac_px", "> 0 pixels")
        need(0 < self.ransac_conf < 1, "ransac_conf", "ransac_conf", "a confidence in (0, 1)")
        need(self.pose_estimator in estimation.POSE_ESTIMATORS, "pose_estimator", "--pose-estimator",
             f"one of {sorted(estimation.POSE_ESTIMATORS)}")
        need(pos(self.gt_support_px), "gt_support_px", "--gt-support-px", "> 0 pixels")
        need(isinstance(self.viz, int) and self.viz >= 0, "viz", "--viz", "an int >= 0")
        need(isinstance(self.timing_pairs, int) and self.timing_pairs >= 0, "timing_pairs", "timing_pairs", "an int >= 0")
        need(isinstance(self.seed, int) and self.seed >= 0, "seed", "--seed", "an int >= 0")
        need(isinstance(self.pose_repeats, int) and not isinstance(self.pose_repeats, bool) and self.pose_repeats >= 1,
             "pose_repeats", "--pose-repeats", "an int >= 1")
        need(self.protocol in PROTOCOLS, "protocol", "--protocol", f"one of {', '.join(PROTOCOLS)}")

    @property
    def rules(self) -> Protocol:
        """The :class:`jaxglue.protocol.Protocol` named by ``protocol``."""
        return get_protocol(self.protocol)


# ----------------------------------------------------------------------------- methods

class Method(NamedTuple):
    """name; run(pair, prior or None) -> (matches0 [N_A], scores0 [N_A] or None, model params or
    None); uses_prior: whether the prior is an input (then it runs at every noise level)."""

    name: str
    run: Callable
    uses_prior: bool
    params: MatcherParams | None = None


def model_method(name: str, params: MatcherParams, use_prior: bool = True) -> Method:
    """A checkpoint as a method; use_prior=False runs a prior model with ``prior=None`` (no
    motion estimate: the SLAM case of a lost or missing IMU)."""
    with_prior = use_prior and params.config.uses_prior

    def run(pair: EvalPair, pp: Prior | None):
        prior = pp if with_prior else None
        # threshold 0 once; any threshold t is then "score > t" (extract_matches is mutual-then-threshold)
        r = match(params, (pair.feats0.kpts, pair.feats1.kpts), (pair.feats0.desc, pair.feats1.desc), prior,
                  image_size=(pair.size0, pair.size1), scores=(pair.feats0.scores, pair.feats1.scores),
                  threshold=0.0)
        return r.matches0, r.matching_scores0

    return Method(name, run, with_prior, params)


def method_threshold(m: Method, cfg: EvalConfig) -> float | None:
    """The confidence a model method's matches are counted at: ``cfg.threshold``, else the
    model's own ``match_threshold``; None for methods without confidences (baselines)."""
    if m.params is None:
        return None
    return cfg.threshold if cfg.threshold is not None else m.params.config.match_threshold


MUTUAL_NN = "mutual NN"  # the baseline every rotation AUC is compared with (paired bootstrap)


def baseline_methods(cfg: EvalConfig) -> list[Method]:
    out = [Method(MUTUAL_NN, lambda p, _: (baselines.mutual_nearest_neighbour(p.feats0.desc, p.feats1.desc), None),
                  False),
           Method(f"FLANN ratio {cfg.flann_ratio:g}",
                  lambda p, _: (baselines.flann_ratio_match(p.feats0.desc, p.feats1.desc, cfg.flann_ratio,
                                                            seed=cfg.seed), None), False)]
    for r in cfg.guided_radii:
        def run(p, pp, r=r):
            return baselines.guided_match(p.feats0.desc, p.feats1.desc, p.feats1.kpts, pp.pred_AB, pp.valid_A, r,
                                          cfg.guided_ratio), None
        out.append(Method(f"guided r={r:g}px", run, True))
    return out


# ----------------------------------------------------------------------------- priors

def pair_prior(pair: EvalPair, level: NoiseLevel, rng: np.random.Generator) -> Prior:
    """The prior of `pair` at a noise level (see :class:`NoiseLevel`); its ``pred_AB`` /
    ``valid_A`` are what the guided-search baselines search around."""
    k0, k1 = pair.feats0.kpts, pair.feats1.kpts
    if pair.kind == "homography":
        H = pair.H_prior if level.name == "dataset" else _homography_with_error(pair, level, rng)
        return prior_from_homography(k0, k1, H, pair.size0, pair.size1)
    T = pair.T_prior if level.name == "dataset" else pose_with_error(pair.T_gt, level.rot_deg,
                                                                      level.trans_cm / 100, rng)
    return prior_from_pose(pair, T)


def prior_from_pose(pair: EvalPair, T: np.ndarray) -> Prior:
    """The prior of an RGB-D pair built from the motion estimate T [4, 4] (camera 0 into 1) and
    the keypoints' depths, as :func:`pair_prior` builds it at every noise level."""
    f32 = partial(np.asarray, dtype=np.float32)
    return prior_from_keypoint_depth(pair.feats0.kpts, f32(pair.z0), pair.feats1.kpts, f32(pair.z1), f32(pair.K0),
                                     f32(pair.K1), f32(T), pair.size0, pair.size1)


def _homography_with_error(pair: EvalPair, level: NoiseLevel, rng) -> np.ndarray:
    # a rotation error of r degrees moves image points by ~f tan(r); with f ~ the image width
    px = pair.size0[1] * math.tan(math.radians(level.rot_deg))
    return perturb_homography(pair.H_gt, pair.size0, rng, px)


def _warp(kpts, z, K0, K1, T) -> tuple[np.ndarray, np.ndarray]:
    w, _, ok = geometry.warp_points_with_depth(np.asarray(kpts, np.float32), np.asarray(z, np.float32),
                                               np.asarray(K0, np.float32), np.asarray(K1, np.float32),
                                               np.asarray(T, np.float32))
    return np.asarray(w), np.asarray(ok) & (np.asarray(z) > 0)


# ----------------------------------------------------------------------------- geometry per pair

def _matched(pair: EvalPair, m0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    i = np.nonzero(m0 >= 0)[0]
    return i, pair.feats0.kpts[i], pair.feats1.kpts[m0[i]]


def pose_result(pair: EvalPair, m0: np.ndarray, cfg: EvalConfig, order_seed=None) -> dict:
    """Relative pose from the matches m0 [N_A] and its errors; order_seed: RANSAC's sample
    order (None: the matches in keypoint order, see estimation._sample_order)."""
    _, p0, p1 = _matched(pair, m0)
    est = estimation.estimate_relative_pose(p0, p1, pair.K0, pair.K1, cfg.ransac_px, cfg.ransac_conf, order_seed,
                                            cfg.pose_estimator)
    e_R, e_t = estimation.relative_pose_error(est, pair.T_gt)
    return {"err_R": e_R, "err_t": e_t, "err": max(e_R, e_t),
            "inliers": 0 if est is None else int(est.inliers.sum())}


def homography_result(pair: EvalPair, m0: np.ndarray, cfg: EvalConfig) -> dict:
    _, p0, p1 = _matched(pair, m0)
    H = estimation.estimate_homography(p0, p1, cfg.homography_ransac_px)
    return {"corner_err": estimation.homography_error(H, pair.H_gt, pair.size0)}


def gt_error_proxy(pair: EvalPair, cfg: EvalConfig) -> tuple[list[float], list[float]]:
    """Reprojection errors (px) of the RANSAC-inlier mutual-NN matches under the GT pose the
    labels use, and under the dataset's own GT pose (the same list unless GT was refined)."""
    m0 = baselines.mutual_nearest_neighbour(pair.feats0.desc, pair.feats1.desc)
    i, p0, p1 = _matched(pair, m0)
    # always plain RANSAC: the GT proxy must not change with the estimator under test
    est = estimation.estimate_relative_pose(p0, p1, pair.K0, pair.K1, cfg.ransac_px, cfg.ransac_conf)
    if est is None:
        return [], []
    keep = est.inliers & (pair.z0[i] > 0)
    if not keep.any():
        return [], []

    def errors(T):
        w, ok = _warp(p0[keep], pair.z0[i][keep], pair.K0, pair.K1, T)
        return np.linalg.norm(w[ok] - p1[keep][ok], axis=1).astype(float).tolist()

    used = errors(pair.T_gt)
    return used, (used if pair.T_gt_raw is None else errors(pair.T_gt_raw))


# ----------------------------------------------------------------------------- the run

def _level_seed(cfg: EvalConfig, k: int, level: int, repeat: int = 0) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, k, level] + ([repeat] if repeat else []))


def _as_arrays(m0, s0) -> tuple[np.ndarray, np.ndarray | None]:
    """A method's (matches0, scores0 or None) as int64 / float32 NumPy arrays."""
    return np.asarray(m0, np.int64), None if s0 is None else np.asarray(s0, np.float32)


def _thresholded(m: Method, cfg: EvalConfig, m0: np.ndarray, s0: np.ndarray | None) -> np.ndarray:
    """m0 with the matches at or below the method's confidence threshold removed (baselines: m0)."""
    return m0 if s0 is None else np.where(s0 > method_threshold(m, cfg), m0, -1)


def _pose_curve(pair: EvalPair, m0: np.ndarray, s0: np.ndarray, cfg: EvalConfig, order_seed=None) -> list:
    """[[rotation error, pose error] per POSE_THRESHOLDS confidence] of a model's matches."""
    return [[r["err_R"], r["err"]] for r in (pose_result(pair, np.where(s0 > t, m0, -1), cfg, order_seed)
                                             for t in POSE_THRESHOLDS)]


def pose_repeats(pair: EvalPair, m: Method, cfg: EvalConfig, k: int, out: dict, m0, s0) -> None:
    """Repeats 1 .. R-1 of pose pair k's estimates, added to the method's record `out` (whose
    err_R / err / pose_curve are repeat 0, the main table's): ``repeats`` [R, 2] (rotation, pose
    error) and, for a model, ``pose_curve_repeats`` [R-1, thresholds, 2]. Each repeat draws the
    prior error of the first noise level anew (methods that use a prior, which then match again)
    and hands the matches to RANSAC in another order (OpenCV's RANSAC has a fixed random state,
    so the order is what draws other samples)."""
    out["repeats"] = [[out["err_R"], out["err"]]]
    curves = []
    for r in range(1, cfg.pose_repeats):
        if m.uses_prior:
            m0, s0 = _as_arrays(*m.run(pair, pair_prior(pair, cfg.prior_noise[0], _level_seed(cfg, k, 0, r))))
        seed = [cfg.seed, k, r]
        res = pose_result(pair, _thresholded(m, cfg, m0, s0), cfg, order_seed=seed)
        out["repeats"].append([res["err_R"], res["err"]])
        if s0 is not None:
            curves.append(_pose_curve(pair, m0, s0, cfg, seed))
    if curves:
        out["pose_curve_repeats"] = curves


def evaluate(methods: list[Method], dataset, cfg: EvalConfig, out_dir: Path | None = None,
             progress: bool = True, log=print) -> dict:
    """Run every method on every pair of `dataset` (anything with ``len`` and ``eval_pair``).

    Returns the results dictionary (see :func:`summarise`); writes pictures to
    ``out_dir/viz`` when ``cfg.viz`` > 0.
    """
    from tqdm import tqdm

    if len(dataset) == 0 and not getattr(dataset, "failures", []):
        raise EvaluationError("no pairs to evaluate")
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise EvaluationError(f"method names must be unique, got {names}")
    viz_idx = set(np.linspace(0, len(dataset) - 1, cfg.viz).round().astype(int).tolist()) if cfg.viz and len(dataset) else set()
    seen_buckets: dict[str, set] = {m.name: set() for m in methods}
    records, timing = [], []
    for k in tqdm(range(len(dataset)), desc="pairs", disable=not progress, dynamic_ncols=True):
        try:
            pair = dataset.eval_pair(k)
        except (DataError, OSError) as e:
            records.append({"index": k, "failed": f"{type(e).__name__}: {e}"})
            continue
        count = partial(_counts, cfg.rules, pair)
        rec = {"index": k, "name": pair.name, "kind": pair.kind, "gap": pair.gap, "prior_source": pair.prior_source,
               "keypoints": [len(pair.feats0.kpts), len(pair.feats1.kpts)],
               "random_keypoints": int(pair.feats0.random.sum() + pair.feats1.random.sum()),
               "gt_matches": int(np.sum(pair.gt_matches0 >= 0)), "methods": {}}
        t0 = time.perf_counter()
        priors = [pair_prior(pair, lv, _level_seed(cfg, k, li)) for li, lv in enumerate(cfg.prior_noise)]
        rec["prior_ms"] = 1e3 * (time.perf_counter() - t0) / len(priors)
        if pair.kind == "pose":
            rec["gt_proxy_px"], rec["gt_proxy_raw_px"] = gt_error_proxy(pair, cfg)
            rec["gt_refined"] = pair.T_gt_raw is not None
        for m in methods:
            out: dict = {"levels": {}}
            levels = list(enumerate(cfg.prior_noise)) if m.uses_prior else [(0, cfg.prior_noise[0])]
            for li, lv in levels:
                t0 = time.perf_counter()
                m0, s0 = m.run(pair, priors[li])
                dt = time.perf_counter() - t0
                m0, s0 = _as_arrays(m0, s0)
                m_at = _thresholded(m, cfg, m0, s0)
                c = count(m_at)
                out["levels"][lv.name] = list(c)
                if li != 0:
                    continue
                if m.params is not None:
                    key = (bucket_size(len(pair.feats0.kpts)), bucket_size(len(pair.feats1.kpts)))
                    if key not in seen_buckets[m.name]:
                        seen_buckets[m.name].add(key)
                        out["compile_s"] = dt
                    else:
                        out["ms"] = 1e3 * dt
                else:
                    out["ms"] = 1e3 * dt
                out["num_matches"] = int(np.sum(m_at >= 0))
                out["correct"] = list(label_free_correct(pair, m_at))
                if s0 is not None:
                    out["curve"] = [list(count(np.where(s0 > t, m0, -1))) for t in THRESHOLDS]
                    if pair.kind == "pose":
                        out["pose_curve"] = _pose_curve(pair, m0, s0, cfg)
                out.update(pose_result(pair, m_at, cfg) if pair.kind == "pose" else homography_result(pair, m_at, cfg))
                if pair.kind == "pose" and cfg.pose_repeats > 1:
                    pose_repeats(pair, m, cfg, k, out, m0, s0)
                if k in viz_idx and out_dir is not None:
                    _draw(pair, m, m_at, priors[0], Path(out_dir) / "viz", log)
            rec["methods"][m.name] = out
        records.append(rec)
        if len(timing) < cfg.timing_pairs:
            timing.append((pair, priors[0]))
    for name, reason in getattr(dataset, "failures", []):
        records.append({"index": None, "name": name, "failed": reason})
    res = summarise(records, [m.name for m in methods], [m.name for m in methods if m.uses_prior], cfg)
    for m in methods:
        res["methods"][m.name]["ms_median"] = back_to_back_ms(m, timing)
        res["methods"][m.name]["threshold"] = method_threshold(m, cfg)
    return res


def _counts(rules: Protocol, pair: EvalPair, m0: np.ndarray) -> MatchCounts:
    if rules.ignore_rule == "either" and pair.gt_matches1 is None:
        raise EvaluationError(f"pair {pair.name}: protocol {rules.name} needs B's GT labels (EvalPair.gt_matches1)")
    return rules.counts(m0, pair.gt_matches0, pair.gt_matches1)


def label_free_correct(pair: EvalPair, m0: np.ndarray) -> tuple[int, int]:
    """(correct, predicted) matches of m0 [N_A] without labels: epipolar-correct under the GT
    pose (RGB-D pairs) or within 3 px under the GT homography (:mod:`jaxglue.metrics`)."""
    if pair.kind == "homography":
        return homography_correct(m0, pair.feats0.kpts, pair.feats1.kpts, pair.H_gt)
    return epipolar_correct(m0, pair.feats0.kpts, pair.feats1.kpts, pair.K0, pair.K1, pair.T_gt)


def back_to_back_ms(m: Method, pairs: list, repeats: int = 3) -> float | None:
    """Median ms per pair of `m` called back to back on `pairs` (already compiled). Inside the
    evaluation loop every call follows RANSAC and NumPy work whose BLAS threads still spin on
    the same cores, which inflated the model's time by 40-60 % on a 2-core CPU; this is the
    number a matcher in a SLAM loop sees."""
    ts = []
    for pair, pp in pairs:
        m.run(pair, pp)  # warm (and compile a bucket first seen here)
        for _ in range(repeats):
            t0 = time.perf_counter()
            m.run(pair, pp)
            ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts)) if ts else None


def _draw(pair: EvalPair, m: Method, m0, pp: Prior, folder: Path, log) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    try:
        img0, img1 = pair.images()
    except DataError as e:
        log(f"viz: {pair.name}: {e}")
        return
    stem = pair.name.replace("/", "_")
    viz.draw_matches(img0, img1, pair.feats0.kpts, pair.feats1.kpts, m0, pair.gt_matches0,
                     folder / f"{_slug(m.name)}__{stem}.png", f"{m.name}: {pair.name}")
    if m.params is not None and m.uses_prior:
        viz.draw_attention(m.params, pair, pp, img0, img1,
                           folder / f"attention_{_slug(m.name)}__{stem}.png")


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


# ----------------------------------------------------------------------------- aggregation

def _median(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def _pose_errors(per_pair: list[dict], failed: int, repeats: int) -> np.ndarray:
    """[P + failed, repeats, (rotation, pose)] errors in degrees; pairs that failed to load are inf."""
    e = np.array([p.get("repeats", [[p["err_R"], p["err"]]]) for p in per_pair], np.float64).reshape(-1, repeats, 2)
    return np.concatenate([e, np.full((failed, repeats, 2), math.inf)])


def summarise(records: list[dict], methods: list[str], prior_methods: list[str], cfg: EvalConfig) -> dict:
    """Aggregate per-pair records into the results dictionary written to results.json."""
    ok = [r for r in records if "failed" not in r]
    failed = [{"name": r.get("name"), "index": r.get("index"), "reason": r["failed"]} for r in records if "failed" in r]
    pose = [r for r in ok if r["kind"] == "pose"]
    homo = [r for r in ok if r["kind"] == "homography"]
    # a failed pair counts against the geometry metric of its dataset's kind (pose if mixed)
    fail_h = len(failed) if (homo and not pose) else 0
    fail_pose = len(failed) - fail_h
    res: dict = {"pairs": len(ok) + len(failed), "failed_pairs": failed, "pose_pairs": len(pose) + fail_pose,
                 "homography_pairs": len(homo) + fail_h, "methods": {}, "prior_noise": {}, "f1_curve": {}, "per_gap": {},
                 "levels": [lv.name for lv in cfg.prior_noise], "thresholds": list(THRESHOLDS),
                 "pose_curve": {}, "pose_thresholds": list(POSE_THRESHOLDS), "auc_thresholds": list(cfg.auc_thresholds)}
    if ok:
        kp = np.array([r["keypoints"] for r in ok])
        res["keypoints"] = {"mean0": float(kp[:, 0].mean()), "mean1": float(kp[:, 1].mean()),
                            "random_fraction": float(sum(r["random_keypoints"] for r in ok) / kp.sum()),
                            "gt_matches_mean": float(np.mean([r["gt_matches"] for r in ok]))}
        res["prior_ms_median"] = _median([r["prior_ms"] for r in ok])
        res["prior_sources"] = sorted({r["prior_source"] for r in ok})
    level0 = cfg.prior_noise[0].name
    rot_errors: dict[str, list[float]] = {}  # per method, per pose pair (failures inf)
    for name in methods:
        per = [r["methods"][name] for r in ok]
        c = sum((MatchCounts(*p["levels"][level0]) for p in per), MatchCounts(0, 0, 0))
        correct = np.sum([p.get("correct", [0, 0]) for p in per], 0) if per else np.zeros(2)
        row: dict = {"precision": c.precision, "recall": c.recall, "f1": c.f1, "tp": c.tp, "fp": c.fp, "fn": c.fn,
                     "matches_mean": float(np.mean([p["num_matches"] for p in per])) if per else 0.0,
                     # label-free: share of all predicted matches that are geometrically correct
                     "epipolar_precision": float(correct[0] / correct[1]) if correct[1] else 0.0,
                     "correct_mean": float(correct[0] / len(per)) if per else 0.0,
                     "ms_in_loop_median": _median([p.get("ms") for p in per]),
                     "compile_s": [round(p["compile_s"], 3) for p in per if "compile_s" in p]}
        if res["pose_pairs"]:
            e = _pose_errors([r["methods"][name] for r in pose], fail_pose, cfg.pose_repeats)  # [P, R, 2]
            rot = rot_errors[name] = e[..., 0]
            row["pose_auc"] = estimation.repeated_pose_auc(e[..., 1], cfg.auc_thresholds)
            row["rotation_auc"] = estimation.repeated_pose_auc(rot, cfg.auc_thresholds)
            row["pose_failures"] = int(np.sum(~np.isfinite(e[:, 0, 1])))  # of the main estimate (repeat 0)
            row["rotation_error_median_deg"] = float(np.median(rot)) if rot.size else None
            if cfg.pose_repeats > 1:
                row["rotation_auc_repeats"] = [estimation.pose_auc(rot[:, r], cfg.auc_thresholds[:1])[0]
                                               for r in range(rot.shape[1])]
        if res["homography_pairs"]:
            ce = np.array([r["methods"][name]["corner_err"] for r in homo] + [math.inf] * fail_h)
            fin = ce[np.isfinite(ce)]
            row["homography"] = {"mean_corner_error_px": float(fin.mean()) if len(fin) else None,
                                 "median_corner_error_px": float(np.median(ce)),
                                 "failures": int((~np.isfinite(ce)).sum()),
                                 **{f"acc@{t:g}px": float(np.mean(ce < t)) for t in cfg.homography_acc_px}}
        res["methods"][name] = row
        curves = [p["curve"] for p in per if "curve" in p]
        if curves:
            tot = np.sum(np.array(curves), 0)  # [T, 3]
            cs = [MatchCounts(*map(int, t)) for t in tot]
            res["f1_curve"][name] = {"f1": [x.f1 for x in cs], "precision": [x.precision for x in cs],
                                     "recall": [x.recall for x in cs]}
        pcs = [[p["pose_curve"]] + p.get("pose_curve_repeats", []) for p in (r["methods"][name] for r in pose)
               if "pose_curve" in p]
        if pcs:
            e = np.array(pcs, np.float64)  # [pairs, repeats, T, (rotation, pose)]
            e = np.concatenate([e, np.full((fail_pose, *e.shape[1:]), math.inf)])
            res["pose_curve"][name] = {
                key: [estimation.repeated_pose_auc(e[:, :, t, i], cfg.auc_thresholds) for t in range(e.shape[2])]
                for i, key in enumerate(("rotation_auc", "pose_auc"))}
    for lv in cfg.prior_noise:
        res["prior_noise"][lv.name] = {}
        for name in prior_methods:
            c = sum((MatchCounts(*r["methods"][name]["levels"][lv.name]) for r in ok), MatchCounts(0, 0, 0))
            res["prior_noise"][lv.name][name] = {"precision": c.precision, "recall": c.recall, "f1": c.f1}
    gaps = sorted({r["gap"] for r in pose if r["gap"] is not None})
    for g in gaps:
        rs = [r for r in pose if r["gap"] == g]
        proxy = [e for r in rs for e in r["gt_proxy_px"]]
        raw = [e for r in rs for e in r.get("gt_proxy_raw_px", r["gt_proxy_px"])]
        med = float(np.median(proxy)) if proxy else None
        entry = {"pairs": len(rs), "gt_proxy_px": med, "gt_proxy_matches": len(proxy),
                 "gt_proxy_unrefined_px": float(np.median(raw)) if raw else None,
                 "gt_refined_pairs": int(sum(r.get("gt_refined", False) for r in rs)),
                 "supported": bool(med is not None and med <= cfg.gt_support_px), "f1": {}, "rotation_auc": {}}
        for name in methods:
            c = sum((MatchCounts(*r["methods"][name]["levels"][level0]) for r in rs), MatchCounts(0, 0, 0))
            entry["f1"][name] = c.f1
            entry["rotation_auc"][name] = estimation.repeated_pose_auc(
                _pose_errors([r["methods"][name] for r in rs], 0, cfg.pose_repeats)[..., 0], cfg.auc_thresholds)
        res["per_gap"][str(g)] = entry
    if res["pose_pairs"] and MUTUAL_NN in methods:
        for name in methods:
            if name != MUTUAL_NN:
                d, lo, hi = estimation.paired_auc_difference(rot_errors[name], rot_errors[MUTUAL_NN],
                                                             cfg.auc_thresholds[0],
                                                             seed=cfg.seed)
                res["methods"][name]["rotation_auc_vs_mutual_nn"] = {"difference": d, "ci95": [lo, hi]}
    res["records"] = records
    return res


# ----------------------------------------------------------------------------- reports

def _f(x, digits=3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def markdown_table(res: dict, cfg: EvalConfig) -> str:
    """The results as markdown: main table, prior-noise table, per-gap table."""
    ts = "/".join(f"{t:g}" for t in cfg.auc_thresholds)
    has_pose, has_h = res["pose_pairs"] > 0, res["homography_pairs"] > 0
    head = ["method", "P", "R", "F1", "epi. P" if has_pose and not has_h else "geo. P", "correct/pair"]
    if has_pose:
        head += [f"pose AUC@{ts}°", f"rot AUC@{ts}°", "pose fail"]
    if has_h:
        head += ["H corner err px", *[f"Acc_H@{t:g}px" for t in cfg.homography_acc_px]]
    head += ["matches", "ms/pair"]
    lines = [f"| {' | '.join(head)} |", "|" + "---|" * len(head)]
    for name, r in res["methods"].items():
        cells = [name, _f(r["precision"]), _f(r["recall"]), _f(r["f1"]), _f(r.get("epipolar_precision")),
                 _f(r.get("correct_mean"), 0)]
        if has_pose:
            cells += ["/".join(f"{100 * a:.1f}" for a in r["pose_auc"]),
                      "/".join(f"{100 * a:.1f}" for a in r["rotation_auc"]), str(r["pose_failures"])]
        if has_h:
            h = r.get("homography", {})
            cells += [_f(h.get("mean_corner_error_px"), 2), *[_f(h.get(f"acc@{t:g}px")) for t in cfg.homography_acc_px]]
        cells += [f"{r['matches_mean']:.0f}", _f(r["ms_median"], 1)]
        lines.append(f"| {' | '.join(cells)} |")
    out = ["\n".join(lines)]
    kp = res.get("keypoints")
    notes = [f"{res['pairs']} pairs ({len(res['failed_pairs'])} failed to load); {cfg.rules.describe()}",
             f"prior of the main table: {cfg.prior_noise[0].name} ('dataset' = the pair's own IMU / perturbed-GT / "
             f"noisy-H prior; else the GT pose with that error)",
             f"epi. P / correct per pair (label-free, every predicted match): symmetric epipolar error under the GT pose "
             f"< 5e-4 in normalised coordinates (SuperGlue's); homography pairs (geo. P): within 3 px under the GT H",
             f"CPU: {res.get('cpu') or cpu_info().describe()}"]
    at = {n: r.get("threshold") for n, r in res["methods"].items() if r.get("threshold") is not None}
    if at:
        notes.append("models counted at confidence > " + ", ".join(f"{t:g} ({n})" for n, t in at.items())
                     + (" (--threshold)" if cfg.threshold is not None else " (each model's match_threshold)"))
    if kp:
        notes.append(f"keypoints per image {kp['mean0']:.0f}/{kp['mean1']:.0f} ({100 * kp['random_fraction']:.0f} % "
                     f"random fill), {kp['gt_matches_mean']:.0f} GT matches per pair")
        notes.append(f"prior: {', '.join(res['prior_sources'])}; building it took {_f(res['prior_ms_median'], 1)} ms "
                     f"per pair (not in ms/pair)")
    loop = {n: r.get("ms_in_loop_median") for n, r in res["methods"].items()}
    notes.append(f"ms/pair: median of back-to-back calls on the first {cfg.timing_pairs} pairs (inside the "
                 f"evaluation loop: " + ", ".join(f"{n} {_f(v, 1)}" for n, v in loop.items()) + ")")
    if has_pose:
        notes.append(f"relative pose: {cfg.pose_estimator} (--pose-estimator), {cfg.ransac_px:g} px, "
                     f"confidence {cfg.ransac_conf:g}")
        reps = {n: r["rotation_auc_repeats"] for n, r in res["methods"].items() if "rotation_auc_repeats" in r}
        if reps:
            notes.append(f"pose and rotation AUC: mean over {cfg.pose_repeats} estimates per pair (--pose-repeats; each "
                         f"after the first with a new draw of the {res['levels'][0]} prior error and a new RANSAC "
                         f"sample order); rotation AUC@{cfg.auc_thresholds[0]:g}° of single repeats: " + "; ".join(
                             f"{n} {100 * min(v):.1f}-{100 * max(v):.1f}" for n, v in reps.items()))
    vs = {n: r["rotation_auc_vs_mutual_nn"] for n, r in res["methods"].items() if "rotation_auc_vs_mutual_nn" in r}
    if vs:
        notes.append(f"rotation AUC@{cfg.auc_thresholds[0]:g}° minus {MUTUAL_NN}'s, with a 95 % paired-bootstrap "
                     f"interval over the pairs: " + "; ".join(
                         f"{n} {100 * v['difference']:+.1f} [{100 * v['ci95'][0]:+.1f}, {100 * v['ci95'][1]:+.1f}]"
                         for n, v in vs.items()))
    compile_s = {n: r["compile_s"] for n, r in res["methods"].items() if r["compile_s"]}
    if compile_s:
        notes.append("compile (first call per keypoint bucket, s): "
                     + "; ".join(f"{n}: {', '.join(f'{c:.1f}' for c in v)}" for n, v in compile_s.items()))
    out.append("\n".join(f"- {n}" for n in notes))
    if len(res["levels"]) > 1 and res["prior_noise"]:
        levels = res["levels"]
        pm = list(next(iter(res["prior_noise"].values())).keys())
        rows = [f"| method | {' | '.join(levels)} |", "|" + "---|" * (len(levels) + 1)]
        for name in pm:
            rows.append(f"| {name} | " + " | ".join(_f(res["prior_noise"][lv][name]["f1"]) for lv in levels) + " |")
        out.append("F1 by prior quality (GT pose + rotation/translation error):\n\n" + "\n".join(rows))
    if res.get("pose_curve"):
        ts_p = res["pose_thresholds"]
        rows = [f"| method | {' | '.join(f'{t:g}' for t in ts_p)} |", "|" + "---|" * (len(ts_p) + 1)]
        for name, c in res["pose_curve"].items():
            f1 = dict(zip(res["thresholds"], res["f1_curve"].get(name, {}).get("f1", [])))
            rows.append(f"| {name} | " + " | ".join(
                f"{100 * a[0]:.1f} ({_f(f1.get(t), 3)})" for t, a in zip(ts_p, c["rotation_auc"])) + " |")
        out.append(f"Models by confidence threshold: rotation AUC@{cfg.auc_thresholds[0]:g}° (F1) with the matches "
                   f"above it:\n\n" + "\n".join(rows))
    if res["per_gap"]:
        names = list(res["methods"])
        rows = [f"| gap | pairs | GT proxy px (unrefined) | refined | supported | "
                f"{' | '.join(f'F1 {n}' for n in names)} |", "|" + "---|" * (5 + len(names))]
        for g, e in res["per_gap"].items():
            rows.append(f"| {g} | {e['pairs']} | {_f(e['gt_proxy_px'], 2)} ({_f(e.get('gt_proxy_unrefined_px'), 2)}) | "
                        f"{e.get('gt_refined_pairs', 0)} | {'yes' if e['supported'] else 'no'} | "
                        + " | ".join(_f(e["f1"][n]) for n in names) + " |")
        out.append(f"Per frame gap (GT proxy: median reprojection error of RANSAC-inlier mutual-NN matches under the "
                   f"GT pose; supported = at most {cfg.gt_support_px:g} px):\n\n" + "\n".join(rows))
    return "\n\n".join(out) + "\n"


def write_outputs(res: dict, cfg: EvalConfig, out_dir: Path, meta: dict) -> dict[str, Path]:
    """results.json (+ per-pair records in pairs.jsonl), results.md and the plots."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    records = res.pop("records", [])
    paths = {"json": out_dir / "results.json", "pairs": out_dir / "pairs.jsonl", "markdown": out_dir / "results.md"}
    doc = {**meta, "config": _jsonable(dataclasses.asdict(cfg)), **res}
    paths["json"].write_text(json.dumps(_jsonable(doc), indent=2))
    with open(paths["pairs"], "w") as f:
        for r in records:
            f.write(json.dumps(_jsonable(r)) + "\n")
    paths["markdown"].write_text(markdown_table(res, cfg))
    res["records"] = records
    if res["f1_curve"] or res["methods"]:
        paths["f1_curve"] = viz.plot_f1_curve(res, out_dir / "f1_threshold.png")
    if len(res["levels"]) > 1 and res["prior_noise"]:
        paths["prior_noise"] = viz.plot_prior_noise(res, out_dir / "prior_noise.png")
    if res["per_gap"]:
        paths["per_gap"] = viz.plot_per_gap(res, cfg.gt_support_px, out_dir / "per_gap.png")
    return paths


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# ----------------------------------------------------------------------------- checkpoints + data

def resolve_checkpoint(path: str | Path) -> tuple[str, MatcherParams, dict]:
    """(row name, params, metadata) of a model folder (jaxglue.json inside) or of a training
    run folder (its best/ model, else latest/). EvaluationError with what was expected."""
    try:
        p = checkpoint.model_folder(path)  # a folder, a run folder, or a shipped model name ("pretrained")
    except ValueError as e:
        raise EvaluationError(f"--ckpt: {e}") from e
    if not p.exists():
        raise EvaluationError(f"--ckpt: {p} does not exist (nor is it a shipped model: "
                              f"{', '.join(checkpoint.PRETRAINED)})")
    if not (p / checkpoint.META).is_file():
        raise EvaluationError(f"--ckpt: {p} is neither a jaxglue model folder (with {checkpoint.META}) nor a "
                              f"training run folder (with best/ or latest/)")
    try:
        meta = checkpoint.read_metadata(p)
        params = checkpoint.load(p)
    except ValueError as e:
        raise EvaluationError(f"--ckpt: {e}") from e
    name = p.parent.name if p.name in ("best", "latest") else (str(path) if str(path) in checkpoint.PRETRAINED else p.name)
    if p.name == "latest":
        name += "/latest"
    return name, params, meta


def data_config_for(metas: list[dict], overrides: dict):
    """The DataConfig to evaluate on: the first checkpoint's training data settings (same
    synthetic world, features and cache), with the given overrides (None = keep)."""
    base: dict = {}
    for m in metas:
        d = m.get("extra", {}).get("configs", {}).get("data")
        if d:
            base = {k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(DataConfig)}}
            break
    trained_on = base.get("dataset")
    if overrides.get("dataset") and overrides["dataset"] != trained_on:
        base.pop("data_root", None)  # the training data's folder belongs to the other dataset
    # every split is scored with SuperGlue's depth-only labels, whatever a model trained with
    base["epipolar_labels"] = False
    base.update({k: v for k, v in overrides.items() if v is not None})
    if "dataset" not in base:
        raise EvaluationError("--dataset: required when no checkpoint records its training data")
    unknown = [n for n in str(base["dataset"]).split(",") if n.strip() not in DATASETS]
    if unknown:
        raise EvaluationError(f"--dataset: unknown dataset {unknown[0]!r}; expected one of {', '.join(DATASETS)}, "
                              f"or several joined by commas")
    needs_root = [n for n in base["dataset"].split(",") if n.strip() != "synthetic"]
    if needs_root and not base.get("data_root"):
        raise EvaluationError(f"--data-root: required for --dataset {base['dataset']}")
    return DataConfig(**base)


def evaluation_pairs(dcfg, split: str, limit: int | None, log=print):
    """The pairs of `split` ("train" | "val" | "test" | "all") with at most `limit` of them
    (evenly spaced, deterministic)."""
    which = ("train", "val", "test") if split == "all" else (split,)
    try:
        splits = build_splits(dcfg, log, which=which, require_train=False)
    except DataError as e:
        raise EvaluationError(str(e)) from e
    parts = [splits[s] for s in which]
    ds = parts[0] if len(parts) == 1 else ConcatDataset([p for part in parts for p in part.parts])
    if len(parts) > 1:
        ds.failures = [f for part in parts for f in part.failures]
    if len(ds) == 0 and not ds.failures:
        hint = (" (datasets with fewer than 3 sequences are split by frames: the last 20 % or --test-frames "
                "are the test split; --split all evaluates the train, val and test splits together)" if split != "all" else "")
        raise EvaluationError(f"no pairs with ground truth in the {split} split of {dcfg.dataset}{hint}; pairs need "
                              f"GT poses and depth (overlap >= 0.3, >= 50 GT matches) or homographies")
    if limit is not None and len(ds) > limit:
        idx = np.unique(np.linspace(0, len(ds) - 1, limit).round().astype(int))
        sub = Subset(ds, idx)
        sub.failures = ds.failures
        ds = sub
    return ds


def with_compute_dtypes(loaded: list[tuple[str, MatcherParams, dict]], ckpts: list[str],
                        compute_dtypes: Sequence[str] | None):
    """Each checkpoint once per requested compute dtype (None = as loaded: "auto"); rows get a
    " [bfloat16]"-style suffix when the dtype is not the one the model was trained with.
    Returns (loaded, ckpts)."""
    if not compute_dtypes:
        return loaded, ckpts
    out, paths = [], []
    for (name, params, meta), c in zip(loaded, ckpts):
        for dt in dict.fromkeys(compute_dtypes):
            try:
                p = params.with_compute_dtype(dt)
            except ValueError as e:
                raise EvaluationError(f"--compute-dtype: {e}") from e
            trained = meta.get("model", {}).get("compute_dtype", "float32")
            out.append((name if dt == trained else f"{name} [{dt}]", p, meta))
            paths.append(c)
    return out, paths


def evaluate_checkpoints(ckpts: list[str], data_overrides: dict, split: str, limit: int | None,
                         cfg: EvalConfig, out_dir: Path, progress: bool = True, log=print,
                         compute_dtypes: Sequence[str] | None = None) -> tuple[dict, dict]:
    """The whole ``evaluate.py`` job: load, build pairs, run, write. Returns (results, paths).

    compute_dtypes: run every checkpoint in each of these matrix-product dtypes (one row each);
    None = each in the dtype it was saved with.
    """
    if limit is not None and (not isinstance(limit, int) or limit < 1):
        raise EvaluationError(f"--limit: expected at least 1 pair, got {limit!r}")
    if split not in ("test", "val", "train", "all"):
        raise EvaluationError(f"--split: expected test, val, train or all, got {split!r}")
    loaded, ckpts = with_compute_dtypes([resolve_checkpoint(c) for c in ckpts], ckpts, compute_dtypes)
    names = [n for n, _, _ in loaded]
    names = [n if names.count(n) == 1 else f"{n} [{k}]" for k, n in enumerate(names)]
    # the protocol fixes keypoints and label rules, whatever the checkpoints trained with
    dcfg = data_config_for([m for _, _, m in loaded], {**data_overrides, **cfg.rules.data_overrides()})
    for (_, params, _), n in zip(loaded, names):
        want = DESCRIPTOR_DIM[dcfg.extractor]
        if params.config.descriptor_dim != want:
            raise EvaluationError(f"--ckpt {n}: the model takes {params.config.descriptor_dim}-dim descriptors but "
                                  f"the {dcfg.extractor} features have {want}; evaluate models of one extractor together")
    ds = evaluation_pairs(dcfg, split, limit, log)
    log(f"protocol {cfg.protocol}: {cfg.rules.summary}")
    log(f"evaluating {len(ds)} {split} pairs of {dcfg.dataset}"
        + (f" ({len(ds.failures)} unreadable)" if getattr(ds, "failures", None) else "")
        + f" with {len(names)} checkpoint(s) and {len(cfg.guided_radii) + 2} baselines")
    for line in dict.fromkeys(f"{n}: {describe_compute_dtype(p.config.compute_dtype)}" for n, (_, p, _) in zip(names, loaded)):
        log(line)
    methods = [model_method(n, p) for n, (_, p, _) in zip(names, loaded)]
    if cfg.without_prior:
        methods += [model_method(f"{n} prior=None", p, use_prior=False)
                    for n, (_, p, _) in zip(names, loaded) if p.config.uses_prior]
    methods += baseline_methods(cfg)
    res = evaluate(methods, ds, cfg, out_dir, progress, log)
    meta = {"jaxglue_version": __version__, "dataset": dcfg.dataset, "split": split, "protocol": cfg.protocol,
            "cpu": cpu_info().describe(),
            "data": dataclasses.asdict(dcfg),
            "checkpoints": {n: {"path": str(Path(c).absolute()), "model": dataclasses.asdict(p.config),
                                "compute_dtype_used": resolve_compute_dtype(p.config.compute_dtype),
                                "step": m.get("extra", {}).get("step")}
                            for n, c, (_, p, m) in zip(names, ckpts, loaded)}}
    paths = write_outputs(res, cfg, out_dir, meta)
    return res, paths
