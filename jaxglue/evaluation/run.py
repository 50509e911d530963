"""Running matchers on evaluation pairs: methods (models and baselines), priors at each noise
level, per-pair counts, label-free checks, relative pose / homography and timing."""

from __future__ import annotations

import math
import time
from functools import partial
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from jaxglue import baselines, estimation, geometry, viz
from jaxglue.api import bucket_size, match
from jaxglue.data import DataError
from jaxglue.data.homography import perturb_homography
from jaxglue.data.motion import pose_with_error
from jaxglue.data.pairs import EvalPair
from jaxglue.evaluation.config import (MUTUAL_NN, POSE_THRESHOLDS, THRESHOLDS, EvalConfig, EvaluationError,
                                       NoiseLevel)
from jaxglue.evaluation.report import summarise
from jaxglue.metrics import MatchCounts, epipolar_correct, homography_correct
from jaxglue.model import MatcherParams
from jaxglue.prior import Prior, prior_from_homography, prior_from_keypoint_depth
from jaxglue.uncertainty import pose_covariance_for_error
from jaxglue.protocol import Protocol
from jaxglue.two_pass import TwoPassConfig, match_two_pass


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


def two_pass_method(name: str, params: MatcherParams, first_threshold: float | None = None,
                    with_depth: bool = False) -> Method:
    """A prior model without a motion estimate, matched in two passes
    (:func:`jaxglue.two_pass.match_two_pass`): the geometry from the first pass's matches above
    `first_threshold` (default: the model's threshold), then its prior. `with_depth`: RGB-D
    pairs give the keypoints' depths and intrinsics, so the geometry is a PnP pose (a point
    prior); otherwise, and on homography pairs, a fundamental matrix (an epipolar prior). The
    evaluation's prior is not used."""
    t = params.config.match_threshold if first_threshold is None else first_threshold
    config = TwoPassConfig(first_threshold=t)

    def run(pair: EvalPair, pp: Prior | None):
        geo = {}
        if with_depth and pair.z0 is not None and pair.K0 is not None:
            geo = dict(depth=(pair.z0, pair.z1), K=(pair.K0, pair.K1))
        r, _ = match_two_pass(params, (pair.feats0.kpts, pair.feats1.kpts), (pair.feats0.desc, pair.feats1.desc),
                              image_size=(pair.size0, pair.size1), scores=(pair.feats0.scores, pair.feats1.scores),
                              threshold=0.0, config=config, **geo)
        return r.matches0, r.matching_scores0

    return Method(name, run, False, params)


def method_threshold(m: Method, cfg: EvalConfig) -> float | None:
    """The confidence a model method's matches are counted at: ``cfg.threshold``, else the
    model's own ``match_threshold``; None for methods without confidences (baselines)."""
    if m.params is None:
        return None
    return cfg.threshold if cfg.threshold is not None else m.params.config.match_threshold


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

def pair_prior(pair: EvalPair, level: NoiseLevel, rng: np.random.Generator, covariance: bool = False) -> Prior:
    """The prior of `pair` at a noise level (see :class:`NoiseLevel`); its ``pred_AB`` /
    ``valid_A`` are what the guided-search baselines search around. `covariance`: a pose level
    also states its error's covariance (``EvalConfig.prior_covariance``)."""
    k0, k1 = pair.feats0.kpts, pair.feats1.kpts
    if pair.kind == "homography":
        H = pair.H_prior if level.name == "dataset" else _homography_with_error(pair, level, rng)
        return prior_from_homography(k0, k1, H, pair.size0, pair.size1)
    if level.name == "dataset":
        return prior_from_pose(pair, pair.T_prior)
    T = pose_with_error(pair.T_gt, level.rot_deg, level.trans_cm / 100, rng)
    cov = pose_covariance_for_error(level.rot_deg, level.trans_cm / 100) if covariance else None
    return prior_from_pose(pair, T, cov)


def prior_from_pose(pair: EvalPair, T: np.ndarray, pose_cov: np.ndarray | None = None) -> Prior:
    """The prior of an RGB-D pair built from the motion estimate T [4, 4] (camera 0 into 1) and
    the keypoints' depths, as :func:`pair_prior` builds it at every noise level; `pose_cov`
    [6, 6] adds per-keypoint widths (:func:`jaxglue.prior.prior_from_keypoint_depth`)."""
    f32 = partial(np.asarray, dtype=np.float32)
    return prior_from_keypoint_depth(pair.feats0.kpts, f32(pair.z0), pair.feats1.kpts, f32(pair.z1), f32(pair.K0),
                                     f32(pair.K1), f32(T), pair.size0, pair.size1, pose_cov=pose_cov)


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
            m0, s0 = _as_arrays(*m.run(pair, pair_prior(pair, cfg.prior_noise[0], _level_seed(cfg, k, 0, r), cfg.prior_covariance)))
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
        priors = [pair_prior(pair, lv, _level_seed(cfg, k, li), cfg.prior_covariance) for li, lv in enumerate(cfg.prior_noise)]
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
    return rules.counts(m0, pair.gt_matches0, pair.gt_matches1, pair.feats0.kpts, pair.feats1.kpts)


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
