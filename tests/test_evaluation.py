"""Evaluation: geometry metrics on exact cases, AUC by hand, baselines, and evaluate.py end to
end on a tiny synthetic run and on the real samples in ../shared/data."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

import jaxglue
from conftest import REPO
from jaxglue import baselines, estimation
from jaxglue.data.homography import HomographyDataset, HomographyPair
from jaxglue.evaluation import (EvalConfig, NoiseLevel, baseline_methods, evaluate, markdown_table,
                                parse_noise_levels)
from jaxglue.features import FeatureConfig
from jaxglue.metrics import match_counts


def cli(script: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / script), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


# ----------------------------------------------------------------------------- geometry metrics

def exact_two_view(rng, n=200):
    """Points in front of two cameras: (pts0, pts1, K, T_01) with exact projections."""
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)]
    rvec = np.array([0.05, -0.12, 0.03])
    R, _ = cv2.Rodrigues(rvec)
    t = np.array([0.4, -0.05, 0.1])
    X1 = X @ R.T + t
    p0 = (X / X[:, 2:]) @ K.T
    p1 = (X1 / X1[:, 2:]) @ K.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return p0[:, :2], p1[:, :2], K, T


def test_relative_pose_of_an_exact_pair_is_exact(rng):
    p0, p1, K, T = exact_two_view(rng)
    est = estimation.estimate_relative_pose(p0, p1, K, K)
    e_R, e_t = estimation.relative_pose_error(est, T)
    assert e_R < 1e-3 and e_t < 1e-2, (e_R, e_t)
    assert est.inliers.mean() > 0.95
    # the inverse motion is a different pose: its error is large (the convention is tested)
    e_R_inv, _ = estimation.relative_pose_error(est, np.linalg.inv(T))
    assert e_R_inv > 5


def test_pose_failures_and_error_definitions(rng):
    p0, p1, K, _ = exact_two_view(rng, 4)
    assert estimation.estimate_relative_pose(p0, p1, K, K) is None  # < 5 matches
    assert estimation.relative_pose_error(None, np.eye(4)) == (np.inf, np.inf)
    assert estimation.translation_error_deg([0, 0, 1], [0, 0, -2]) == pytest.approx(0.0)   # sign-free
    assert estimation.translation_error_deg([1, 0, 0], [0, 0, 1]) == pytest.approx(90.0)
    assert estimation.translation_error_deg([1, 0, 0], [0, 0, 0]) == 0.0                   # no baseline
    R, _ = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(7.0)]))
    assert estimation.rotation_error_deg(R, np.eye(3)) == pytest.approx(7.0, abs=1e-9)
    with pytest.raises(ValueError, match="NaN"):
        estimation.estimate_relative_pose(np.full((6, 2), np.nan), np.zeros((6, 2)), K, K)


def test_usac_estimator_recovers_a_pose_through_outliers_and_is_reproducible(rng):
    p0, p1, K, T = exact_two_view(rng, 300)
    p1 = p1 + rng.normal(0, 0.3, p1.shape)                          # keypoint noise
    bad = rng.choice(300, 90, replace=False)                         # 30 % outliers
    p1[bad] = rng.uniform([0, 0], [640, 480], (90, 2))
    errors = {}
    for method in estimation.POSE_ESTIMATORS:
        est = estimation.estimate_relative_pose(p0, p1, K, K, method=method)
        errors[method] = estimation.relative_pose_error(est, T)
        assert est.inliers[bad].mean() < 0.1 and np.delete(est.inliers, bad).mean() > 0.8, method
        again = estimation.estimate_relative_pose(p0, p1, K, K, method=method)
        np.testing.assert_array_equal(again.R, est.R)
    # plain RANSAC keeps the best 5-point sample's E; USAC's local optimisation refits on the
    # inliers, which averages the 0.3 px keypoint noise away
    assert errors["ransac"][0] < 1.0 and errors["ransac"][1] < 5.0, errors
    assert errors["usac_accurate"][0] < 0.2 and errors["usac_accurate"][1] < 1.0, errors
    assert errors["usac_accurate"][0] < errors["ransac"][0], errors
    with pytest.raises(ValueError, match="method: expected one of"):
        estimation.estimate_relative_pose(p0, p1, K, K, method="lmeds")
    with pytest.raises(ValueError, match="--pose-estimator"):
        EvalConfig(pose_estimator="magsac")


def test_ransac_sample_order_is_the_seed_and_inliers_keep_the_callers_order(rng):
    p0, p1, K, T = exact_two_view(rng, 300)
    p1 = p1 + rng.normal(0, 0.5, p1.shape)
    bad = rng.choice(300, 90, replace=False)
    p1[bad] = rng.uniform([0, 0], [640, 480], (90, 2))
    for method in estimation.POSE_ESTIMATORS:
        default = estimation.estimate_relative_pose(p0, p1, K, K, method=method)
        # OpenCV's RANSAC has a fixed random state: cv2.setRNGSeed does not change its samples
        cv2.setRNGSeed(12345)
        np.testing.assert_array_equal(estimation.estimate_relative_pose(p0, p1, K, K, method=method).R, default.R)
        runs = [estimation.estimate_relative_pose(p0, p1, K, K, seed=s, method=method) for s in range(4)]
        for est in runs:  # the mask comes back in the caller's order: it still flags the outliers
            assert est.inliers[bad].mean() < 0.1 and np.delete(est.inliers, bad).mean() > 0.8, method
            assert estimation.relative_pose_error(est, T)[0] < 1.5, method
        np.testing.assert_array_equal(estimation.estimate_relative_pose(p0, p1, K, K, seed=2, method=method).R,
                                      runs[2].R)                                  # a seed is reproducible
    # plain RANSAC keeps the best 5-point sample: other orders give other (slightly different) E
    rots = {tuple(np.round(e.R.ravel(), 9)) for e in (
        estimation.estimate_relative_pose(p0, p1, K, K, seed=s) for s in range(4))}
    assert len(rots) > 1


def test_repeated_pose_auc_is_the_mean_of_its_columns(rng):
    a = rng.uniform(0, 8, (50, 3))
    a[4, 1] = np.inf                                                 # a failed repeat
    cols = [estimation.pose_auc(a[:, r]) for r in range(3)]
    np.testing.assert_allclose(estimation.repeated_pose_auc(a), np.mean(cols, 0))
    assert estimation.repeated_pose_auc(a[:, 0]) == pytest.approx(cols[0])
    # identical repeats = one estimate, also in the paired bootstrap
    b = rng.uniform(0, 8, 50)
    one = estimation.paired_auc_difference(a[:, 0], b)
    three = estimation.paired_auc_difference(np.repeat(a[:, :1], 3, 1), np.repeat(b[:, None], 3, 1))
    np.testing.assert_allclose(three, one)
    d, lo, hi = estimation.paired_auc_difference(a, np.repeat(b[:, None], 3, 1))
    assert d == pytest.approx(np.mean(cols, 0)[0] - estimation.pose_auc(b, (5.0,))[0]) and lo <= d <= hi
    with pytest.raises(ValueError, match="same pairs"):
        estimation.paired_auc_difference(a, a[:, :2])


def test_paired_auc_difference_and_its_bootstrap_interval(rng):
    a = rng.uniform(0, 8, 200)
    d, lo, hi = estimation.paired_auc_difference(a, a)
    assert d == lo == hi == 0.0                                      # a method against itself
    better = a * 0.5                                                 # the same pairs, half the error
    d, lo, hi = estimation.paired_auc_difference(better, a, 5.0)
    assert d == pytest.approx(estimation.pose_auc(better, (5.0,))[0] - estimation.pose_auc(a, (5.0,))[0])
    assert 0 < lo < d < hi
    # pairing: a method that differs by noise on every pair is not "significantly" better
    noisy = np.abs(a + rng.normal(0, 0.5, 200))
    d, lo, hi = estimation.paired_auc_difference(noisy, a, 5.0)
    assert lo < 0 < hi or abs(d) < 0.02
    assert estimation.paired_auc_difference(better, a, 5.0, seed=3) == estimation.paired_auc_difference(
        better, a, 5.0, seed=3)
    with pytest.raises(ValueError, match="same pairs"):
        estimation.paired_auc_difference(a, a[:10])


def test_pose_auc_against_hand_computed_values():
    # curve (0,0) (1,1/3) (3,2/3) then flat to 5: area 1/6 + 1 + 4/3 = 2.5 -> 0.5
    assert estimation.pose_auc([3.0, np.inf, 1.0], (5.0,)) == [pytest.approx(0.5)]
    # up to 2: 1/6 + 1/3 = 0.5 -> 0.25
    assert estimation.pose_auc([1.0, 3.0, np.inf], (2.0,)) == [pytest.approx(0.25)]
    assert estimation.pose_auc([0.0, 0.0], (5.0, 10.0)) == [pytest.approx(1.0), pytest.approx(1.0)]
    assert estimation.pose_auc([np.inf, np.inf], (5.0,)) == [0.0]
    assert estimation.pose_auc([5.0], (5.0,)) == [pytest.approx(0.5)]  # error exactly at the threshold
    with pytest.raises(ValueError, match="NaN"):
        estimation.pose_auc([1.0, np.nan])


def test_known_homography_gives_zero_corner_error(rng):
    H = np.array([[0.9, 0.05, 20.0], [-0.04, 1.1, -10.0], [1e-4, -2e-4, 1.0]])
    p0 = rng.uniform([0, 0], [640, 480], (100, 2))
    p1 = cv2.perspectiveTransform(p0[None], H)[0]
    H_est = estimation.estimate_homography(p0, p1)
    assert estimation.homography_error(H_est, H, (480, 640)) < 1e-4  # px; OpenCV refines in float32
    shifted = np.array([[1, 0, 2.0], [0, 1, 0], [0, 0, 1]]) @ H
    assert estimation.homography_error(shifted, H, (480, 640)) == pytest.approx(2.0)
    assert estimation.homography_error(None, H, (480, 640)) == np.inf
    assert estimation.estimate_homography(p0[:3], p1[:3]) is None


def test_perfect_matches_score_one_and_counts_follow_the_spec():
    gt = np.array([2, 0, -1, -2, 1])
    c = match_counts(gt.clip(-1), gt)
    assert (c.precision, c.recall, c.f1) == (1.0, 1.0, 1.0)
    c = match_counts(np.array([2, 1, 3, 4, -1]), gt)  # 1 TP, wrong j, match of unmatched, ignored, FN
    assert (c.tp, c.fp, c.fn) == (1, 2, 2)


# ----------------------------------------------------------------------------- baselines

def test_guided_matching_window_ratio_and_uniqueness():
    kpts1 = np.array([[100.0, 100], [110, 100], [300, 300], [305, 300]])
    d1 = np.eye(4, 8, dtype=np.float32)
    # A0 predicted at B0 with B0's descriptor; A1 near B2/B3 with an ambiguous descriptor;
    # A2 predicted far from everything; A3 also wants B0 but with a worse descriptor
    d0 = np.stack([d1[0], (d1[2] + d1[3]) / np.sqrt(2), d1[1], 0.8 * d1[0] + 0.6 * d1[1]])
    pred = np.array([[101.0, 100], [302, 300], [500, 50], [99, 101]])
    m = baselines.guided_match(d0, d1, kpts1, pred, np.ones(4, bool), radius_px=7, ratio=0.9)
    assert m.tolist() == [0, -1, -1, -1]
    # a window of 15 px around A2's wrong prediction still finds nothing; invalid predictions never match
    m = baselines.guided_match(d0, d1, kpts1, pred, np.array([False, True, True, True]), 15)
    assert m[0] == -1 and m[2] == -1 and m[3] == 0


def test_flann_and_mnn_recover_a_permutation(rng):
    d0 = rng.normal(size=(300, 128)).astype(np.float32)
    perm = rng.permutation(300)
    d1 = d0[perm] + rng.normal(0, 0.01, (300, 128)).astype(np.float32)
    inv = np.argsort(perm)
    np.testing.assert_array_equal(baselines.mutual_nearest_neighbour(d0, d1), inv)
    m = baselines.flann_ratio_match(d0, d1, 0.7)
    assert np.mean(m == inv) > 0.95 and np.all((m == inv) | (m == -1))


def test_models_are_counted_at_their_own_threshold_unless_asked():
    from jaxglue.evaluation import Method, method_threshold

    p = jaxglue.init(jaxglue.MatcherConfig(descriptor_dim=8, model_dim=8, layers=1, match_threshold=0.65), 0)
    model = Method("m", lambda *a: None, True, p)
    base = Method("b", lambda *a: None, False)
    assert method_threshold(model, EvalConfig()) == 0.65      # what jaxglue.match uses by default
    assert method_threshold(model, EvalConfig(threshold=0.3)) == 0.3
    assert method_threshold(base, EvalConfig()) is None       # no confidences
    with pytest.raises(ValueError, match="--threshold"):
        EvalConfig(threshold=1.0)
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match="--prior-gate"):
            EvalConfig(prior_gate=bad)


def test_noise_levels_parse():
    assert parse_noise_levels("dataset, 0.5/1") == [NoiseLevel("dataset"), NoiseLevel("0.5deg/1cm", 0.5, 1.0)]
    for bad in ("1deg", "a/b", "-1/2", ""):
        with pytest.raises(ValueError, match="--prior-noise"):
            parse_noise_levels(bad)


def test_unreadable_pair_is_counted_as_a_failure(tmp_path, rng):
    img = (rng.uniform(0, 255, (120, 160)) > 128).astype(np.uint8) * 255
    img = cv2.GaussianBlur(img, (5, 5), 1.5)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    H = np.array([[1, 0, 3.0], [0, 1, -2.0], [0, 0, 1]])
    pairs = [HomographyPair("a/ok", tmp_path / "a.png", None, H),
             HomographyPair("a/broken", tmp_path / "a.png", tmp_path / "missing.png", H)]
    ds = HomographyDataset(pairs, "homography", FeatureConfig(max_keypoints=64), tmp_path / "cache")
    res = evaluate(baseline_methods(EvalConfig()), ds, EvalConfig(), progress=False)
    assert res["pairs"] == 2 and res["homography_pairs"] == 2
    assert len(res["failed_pairs"]) == 1 and "missing.png" in res["failed_pairs"][0]["reason"]
    h = res["methods"]["mutual NN"]["homography"]
    assert h["failures"] >= 1 and h["acc@3px"] <= 0.5   # the broken pair counts as a failure


def _pose_pairs(rng, pairs=6, n=150):
    """EvalPairs of points seen by two cameras (depth and exact GT known); a point's descriptor
    is the same up to noise in both views; a fifth of frame 1's keypoints are moved to clutter."""
    from jaxglue.data.pairs import EvalPair
    from jaxglue.features import Features

    out = []
    for k in range(pairs):
        K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
        X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)]
        R, _ = cv2.Rodrigues(rng.normal(0, 0.05, 3))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [0.3, rng.normal(0, 0.05), 0.05]
        X1 = X @ R.T + T[:3, 3]
        p0, p1 = (X / X[:, 2:]) @ K.T, (X1 / X1[:, 2:]) @ K.T
        p1 = p1[:, :2] + rng.normal(0, 0.7, (n, 2))
        d = rng.normal(size=(n, 32))
        d1 = d + rng.normal(0, 0.3, d.shape)
        gt = np.arange(n)
        clutter = rng.choice(n, n // 5, replace=False)
        p1[clutter] = rng.uniform([0, 0], [640, 480], (len(clutter), 2))
        gt[clutter] = -1
        unit = lambda a: (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)  # noqa: E731
        f0 = Features(p0[:, :2].astype(np.float32), unit(d), np.ones(n, np.float32), np.zeros(n, bool))
        f1 = Features(p1.astype(np.float32), unit(d1), np.ones(n, np.float32), np.zeros(n, bool))
        out.append(EvalPair(f"toy/{k}", "pose", f0, f1, (480, 640), (480, 640), gt, "perturbed",
                            lambda: (None, None), 1, K, K, T, T, X[:, 2].astype(np.float32),
                            X1[:, 2].astype(np.float32), gt_matches1=gt.copy()))

    class Pairs(list):
        def eval_pair(self, k):
            return self[k]

    return Pairs(out)


@pytest.mark.slow  # ~17 s (repeated RANSAC over many pairs); python -m pytest -m slow
def test_pose_repeats_average_rotation_auc_and_keep_the_first_estimate(rng):
    ds = _pose_pairs(rng)
    one = EvalConfig(prior_noise=tuple(parse_noise_levels("2/2")), timing_pairs=0)
    four = EvalConfig(prior_noise=one.prior_noise, timing_pairs=0, pose_repeats=4)
    r1 = evaluate(baseline_methods(one), ds, one, progress=False)
    r4 = evaluate(baseline_methods(four), ds, four, progress=False)
    for name, row in r4["methods"].items():
        assert row["f1"] == r1["methods"][name]["f1"]               # counts come from the first estimate
        reps = np.array([rec["methods"][name]["repeats"] for rec in r4["records"]], np.float64)  # [P, 4, 2]
        assert reps.shape == (6, 4, 2)
        first = np.array([[rec["methods"][name]["err_R"], rec["methods"][name]["err"]] for rec in r4["records"]])
        np.testing.assert_array_equal(reps[:, 0], first)              # repeat 0 = the main estimate
        # with one repeat, the AUC is repeat 0's; with four, the mean of the four
        assert r1["methods"][name]["rotation_auc"] == pytest.approx(estimation.pose_auc(reps[:, 0, 0]))
        assert row["rotation_auc"] == pytest.approx(estimation.repeated_pose_auc(reps[..., 0]))
        assert row["rotation_auc"][0] == pytest.approx(np.mean(row["rotation_auc_repeats"]))
        assert row["pose_auc"] == pytest.approx(estimation.repeated_pose_auc(reps[..., 1]))
    # plain RANSAC draws other samples in another order: the repeats are not copies
    mnn = np.array([rec["methods"]["mutual NN"]["repeats"] for rec in r4["records"]])[..., 0]
    assert np.any(mnn[:, 1:] != mnn[:, :1])
    assert "mean over 4 estimates per pair" in markdown_table(r4, four)
    vs = r4["methods"]["guided r=15px"]["rotation_auc_vs_mutual_nn"]
    assert vs["ci95"][0] <= vs["difference"] <= vs["ci95"][1]
    with pytest.raises(ValueError, match="--pose-repeats"):
        EvalConfig(pose_repeats=0)


# ----------------------------------------------------------------------------- end to end

@pytest.mark.slow  # ~2 min on 2 cores (train.py, then evaluate.py with two dtypes); python -m pytest -m slow
def test_evaluate_end_to_end_on_a_tiny_synthetic_run(tmp_path):
    cache, run, out = tmp_path / "cache", tmp_path / "run", tmp_path / "eval"
    r = cli("train.py", "--cache-dir", str(cache), "--synthetic-sequences", "3", "--synthetic-duration", "1",
            "--keypoints", "64", "--max-pairs", "8", "--max-steps", "2", "--batch-size", "2", "--val-pairs", "4",
            "--model-dim", "32", "--layers", "1", "--sinkhorn-iterations", "10", "--workdir", str(run),
            "--compute-dtype", "bfloat16", "--epipolar-labels", "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((run / "config.json").read_text())["data"]["epipolar_labels"] is True
    assert jaxglue.load(run / "best", compute_dtype=None).config.compute_dtype == "bfloat16"  # as trained
    assert jaxglue.load(run / "best").config.compute_dtype == "auto"  # what inference runs with
    # the bf16-trained weights also run in float32: one row per requested dtype. The project
    # protocol: with 64 raw keypoints (standard) no tiny pair reaches the 50 GT matches mining asks
    r = cli("evaluate.py", "--ckpt", str(run), "--out", str(out), "--viz", "1", "--no-progress",
            "--prior-noise", "dataset,1/2", "--compute-dtype", "bfloat16", "float32", "--pose-repeats", "2",
            "--protocol", "project")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| method |" in r.stdout and "mutual NN" in r.stdout
    res = json.loads((out / "results.json").read_text())
    assert res["split"] == "test" and res["dataset"] == "synthetic" and res["pairs"] == 8
    assert set(res["methods"]) == {"run", "run [float32]", "run prior=None", "run [float32] prior=None", "mutual NN",
                                   "FLANN ratio 0.7", "guided r=7px", "guided r=15px"}
    assert res["checkpoints"]["run [float32]"]["model"]["compute_dtype"] == "float32"
    assert res["checkpoints"]["run"]["compute_dtype_used"] == "bfloat16"
    # counted at the model's own match_threshold, the curve's point there is the main row
    run_row = res["methods"]["run"]
    assert run_row["threshold"] == 0.2 and res["methods"]["mutual NN"]["threshold"] is None
    assert res["f1_curve"]["run"]["f1"][res["thresholds"].index(0.2)] == pytest.approx(run_row["f1"])
    assert "models counted at confidence > 0.2 (run)" in (out / "results.md").read_text()
    # two pose estimates per pair (--pose-repeats 2), the AUCs their mean; by confidence, the same
    # RANSAC orders on the same matches at 0.2 give the main row's AUC
    rec = json.loads((out / "pairs.jsonl").read_text().splitlines()[0])["methods"]["run"]
    assert len(rec["repeats"]) == 2 and len(rec["pose_curve_repeats"]) == 1 and len(run_row["rotation_auc_repeats"]) == 2
    pc = res["pose_curve"]["run"]
    assert len(pc["rotation_auc"]) == len(res["pose_thresholds"]) and "mutual NN" not in res["pose_curve"]
    k = res["pose_thresholds"].index(0.2)
    assert pc["rotation_auc"][k] == pytest.approx(run_row["rotation_auc"])
    assert pc["pose_auc"][k] == pytest.approx(run_row["pose_auc"])
    assert "rotation AUC@5° (F1) with the matches above it" in (out / "results.md").read_text()
    # every other method's rotation AUC@5 against mutual NN's, with its bootstrap interval
    vs = run_row["rotation_auc_vs_mutual_nn"]
    assert vs["ci95"][0] <= vs["difference"] <= vs["ci95"][1]
    assert vs["difference"] == pytest.approx(run_row["rotation_auc"][0] - res["methods"]["mutual NN"]["rotation_auc"][0])
    assert "rotation_auc_vs_mutual_nn" not in res["methods"]["mutual NN"]
    assert "paired-bootstrap" in (out / "results.md").read_text() and res["config"]["pose_estimator"] == "ransac"
    assert abs(res["methods"]["run"]["f1"] - res["methods"]["run [float32]"]["f1"]) < 0.1
    for row in res["methods"].values():
        assert 0 <= row["precision"] <= 1 and 0 <= row["recall"] <= 1 and len(row["pose_auc"]) == 3
    # the synthetic GT is exact: descriptor matching works, the IMU-guided search better
    assert res["methods"]["mutual NN"]["f1"] > 0.3
    assert res["methods"]["guided r=7px"]["f1"] >= res["methods"]["mutual NN"]["f1"]
    assert set(res["prior_noise"]) == {"dataset", "1deg/2cm"}
    assert set(res["prior_noise"]["dataset"]) == {"run", "run [float32]", "guided r=7px", "guided r=15px"}
    assert res["methods"]["run"]["compile_s"] and res["methods"]["run"]["ms_median"] > 0
    assert len(res["f1_curve"]["run"]["f1"]) == len(res["thresholds"])
    for g in res["per_gap"].values():
        assert g["gt_proxy_px"] is None or g["gt_proxy_px"] < 1.5  # exact synthetic GT is supported
    for name in ("results.md", "pairs.jsonl", "f1_threshold.png", "prior_noise.png", "per_gap.png"):
        assert (out / name).is_file(), name
    pics = sorted(p.name for p in (out / "viz").iterdir())
    assert any(p.startswith("attention_run__") for p in pics) and any(p.startswith("mutual_NN__") for p in pics)
    assert len((out / "pairs.jsonl").read_text().splitlines()) == 8


@pytest.mark.slow  # ~90 s (three evaluate.py runs with SIFT on real images); python -m pytest -m slow
def test_evaluate_on_real_tum_and_hpatches_samples(tmp_path, shared_data):
    ckpt = jaxglue.save(jaxglue.init(jaxglue.MatcherConfig(model_dim=32, layers=1, sinkhorn_iterations=20)),
                        tmp_path / "untrained")
    r = cli("evaluate.py", "--ckpt", str(ckpt), "--dataset", "tum", "--data-root", str(shared_data / "tum_fr1_rpy"),
            "--split", "all", "--max-pairs-per-sequence", "4", "--cache-dir", str(tmp_path / "cache"),
            "--out", str(tmp_path / "tum"), "--prior-noise", "dataset", "--no-progress", "--prior-gate", "9.21")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "tum" / "results.json").read_text())
    assert res["checkpoints"]["untrained"]["prior_gate_used"] == pytest.approx(9.21)   # --prior-gate reached the model
    # one sequence is split by frames: --split all is its train, val and test frames, each
    # mined with up to --max-pairs-per-sequence pairs
    assert res["pairs"] == 3 * 4 and not res["failed_pairs"]
    mnn = res["methods"]["mutual NN"]
    assert mnn["rotation_auc"][1] > 0.5          # real pairs, small gaps: rotation within 10 degrees
    assert res["methods"]["untrained"]["f1"] < mnn["f1"]
    proxies = [g["gt_proxy_px"] for g in res["per_gap"].values() if g["gt_proxy_px"] is not None]
    assert proxies and all(0.2 < p < 20 for p in proxies)

    r = cli("evaluate.py", "--ckpt", str(ckpt), "--dataset", "hpatches",
            "--data-root", str(shared_data / "hpatches_v_churchill"), "--split", "all",
            "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "hp"), "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "hp" / "results.json").read_text())
    assert res["homography_pairs"] == 5 and res["pose_pairs"] == 0
    h = res["methods"]["mutual NN"]["homography"]
    assert h["median_corner_error_px"] < 5 and h["acc@5px"] >= 0.6
    assert "Acc_H@3px" in (tmp_path / "hp" / "results.md").read_text()
    # --two-pass: the shipped model without a motion estimate, in two passes, has its own row
    # (measured 2026-12-22: F1 82.6 against 72.2 for one pass; a planar scene, F is degenerate)
    r = cli("evaluate.py", "--ckpt", "sift-homog-skip", "--dataset", "hpatches", "--protocol", "standard",
            "--data-root", str(shared_data / "hpatches_v_churchill"), "--split", "all", "--two-pass",
            "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "hp2"), "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "hp2" / "results.json").read_text())["methods"]
    assert res["sift-homog-skip two-pass"]["f1"] > res["sift-homog-skip prior=None"]["f1"] + 0.05


def _evaluate_in_process(capsys, *args: str) -> tuple[int, str]:
    """(exit status, stderr) of evaluate.py's main(args) in this process: the argument and
    checkpoint errors need no fresh interpreter (each costs ~3 s of imports)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("evaluate_cli", REPO / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    capsys.readouterr()
    try:
        rc = mod.main(list(args))
    except SystemExit as e:   # argparse's own errors
        rc = e.code
    return rc, capsys.readouterr().err


def test_evaluate_bad_input(tmp_path, shared_data, capsys):
    r = cli("evaluate.py", "--ckpt", str(tmp_path / "nope"))   # the script itself, once
    assert r.returncode == 2 and "--ckpt" in r.stderr and "does not exist" in r.stderr
    (tmp_path / "notackpt").mkdir()
    rc, err = _evaluate_in_process(capsys, "--ckpt", str(tmp_path / "notackpt"))
    assert rc == 2 and "neither a jaxglue model folder" in err
    ck = jaxglue.save(jaxglue.init(jaxglue.MatcherConfig(model_dim=32, layers=1)), tmp_path / "old")
    meta = json.loads((ck / "jaxglue.json").read_text())
    meta["format"] = 99
    (ck / "jaxglue.json").write_text(json.dumps(meta))
    rc, err = _evaluate_in_process(capsys, "--ckpt", str(ck), "--dataset", "tum", "--data-root", str(tmp_path))
    assert rc == 2 and "format 99" in err
    rc, err = _evaluate_in_process(capsys, "--dataset", "tum")
    assert rc == 2 and "--data-root: required" in err
    # a TUM sequence without groundtruth.txt has no pairs to evaluate
    seq = tmp_path / "nogt" / "seq"
    seq.mkdir(parents=True)
    src = shared_data / "tum_fr1_rpy"
    for name in ("rgb", "depth", "rgb.txt", "depth.txt", "associated.txt", "calibration.txt"):
        if (src / name).exists():
            (seq / name).symlink_to(src / name)
    rc, err = _evaluate_in_process(capsys, "--dataset", "tum", "--data-root", str(tmp_path / "nogt"), "--split", "all",
                                   "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "o"), "--no-progress")
    assert rc == 2 and "no pairs with ground truth in the all split" in err, err[-1000:]
    # one sequence is split by frames: its test split is the last 20 % of the 90 frames (72-89)
    r = cli("evaluate.py", "--dataset", "tum", "--data-root", str(src), "--cache-dir", str(tmp_path / "cache"),
            "--out", str(tmp_path / "o2"), "--no-progress", "--max-pairs-per-sequence", "2", "--prior-noise", "dataset")
    assert r.returncode == 0, r.stderr[-1000:]
    names = [json.loads(line)["name"] for line in (tmp_path / "o2" / "pairs.jsonl").read_text().splitlines()]
    assert len(names) == 2 and all(int(n.split("/")[1][:6]) >= 72 for n in names), names
    rc, err = _evaluate_in_process(capsys, "--dataset", "tum", "--data-root", str(src), "--cache-dir",
                                   str(tmp_path / "cache"), "--out", str(tmp_path / "o3"), "--no-progress",
                                   "--test-frames", "tum=80:80")
    assert rc == 2 and "--test-frames" in err
