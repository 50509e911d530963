"""Evaluation results: per-pair records aggregated into results.json, the markdown tables and
the plots."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from jaxglue import estimation, viz
from jaxglue.evaluation.config import MUTUAL_NN, POSE_THRESHOLDS, THRESHOLDS, EvalConfig
from jaxglue.metrics import MatchCounts
from jaxglue.precision import cpu_info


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
             f"noisy-H prior; else the GT pose with that error"
             + ("; the pose levels state their error's covariance: per-keypoint widths)" if cfg.prior_covariance
                else "; point priors, no covariance)"),
             "epi. P / correct per pair (label-free, every predicted match): symmetric epipolar error under the GT pose "
             "< 5e-4 in normalised coordinates (SuperGlue's); homography pairs (geo. P): within 3 px under the GT H",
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
