"""The analysis scripts: benchmarks/imu_prior_error.py on the real EuRoC V1_01 segment
follows the first-order laws of the error it injects (a gyro bias b gives |b| dt of rotation,
a velocity error V gives V dt of translation); research/rotation_diagnosis.py builds its match
sets as documented; research/protocol_factors.py counts every cell consistently;
research/duplicate_order.py compares the same features in two row orders."""

import argparse
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def load_script(name: str = "imu_prior_error"):
    """benchmarks/<name>.py or research/<name>.py as a module (the folders are not packages)."""
    path = next(p for p in (REPO / "benchmarks" / f"{name}.py", REPO / "research" / f"{name}.py") if p.is_file())
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow  # ~15 s (the research script on real IMU data); python -m pytest -m slow
def test_imu_prior_error_matches_first_order_laws(shared_data, tmp_path):
    root = shared_data / "euroc_v101_micro"
    if not (root / "extra_v101_segment_gt_imu_no_images").is_dir():
        pytest.skip(f"{root}/extra_v101_segment_gt_imu_no_images not found")
    mod = load_script()
    out = tmp_path / "err.json"
    dt, v = 0.1, 0.05
    assert mod.main(["--data", str(root), "--dt", str(dt), "--velocity-error", str(v), "--out", str(out)]) == 0
    rows = {r["case"]: r for r in json.loads(out.read_text())["results"]}
    gt = np.loadtxt(root / "extra_v101_segment_gt_imu_no_images" / "gt0_data.csv", delimiter=",", comments="#")
    bias_deg = np.degrees(np.linalg.norm(gt[:, 11:14], axis=1).mean()) * dt
    ideal = rows["GT bias, GT velocity"]
    assert ideal["pairs"] >= 100
    assert ideal["rot_deg"]["max"] < 0.2 and ideal["trans_cm"]["max"] < 0.3   # converged state
    no_bias = rows["zero bias, GT velocity"]["rot_deg"]["median"]
    assert no_bias == pytest.approx(bias_deg, rel=0.1)
    v_err = rows[f"GT bias, velocity error {v:g} m/s"]["trans_cm"]["median"]
    assert v_err == pytest.approx(100 * v * dt, rel=0.15)
    assert all(r["inside_training_box"] == 1.0 for r in rows.values())


def test_imu_prior_error_rejects_bad_arguments(tmp_path):
    mod = load_script()
    with pytest.raises(SystemExit):
        mod.main(["--dt", "-1"])
    with pytest.raises(SystemExit, match="not found"):
        mod.main(["--data", str(tmp_path)])


def test_rotation_diagnosis_match_sets():
    """The diagnosis' match sets on a hand-made case: keypoints 0-1 with depth, 2-4 without."""
    mod = load_script("rotation_diagnosis")
    model = np.array([5, -1, -1, 7, -1])
    mnn = np.array([5, 6, 7, 8, 9])   # mutual NN's match of keypoint 2 reuses the model's target 7
    depth = np.array([True, True, False, False, False])
    gt = np.array([5, 6, -2, 8, -1])
    s = mod.match_sets(model, mnn, depth, gt)
    assert set(s) == set(mod.SETS)
    np.testing.assert_array_equal(s["model, depth only"], [5, -1, -1, -1, -1])
    np.testing.assert_array_equal(s["mutual NN, depth only"], [5, 6, -1, -1, -1])
    np.testing.assert_array_equal(s["mutual NN, no depth only"], [-1, -1, 7, 8, 9])
    # keypoint 2's target is taken by the model, keypoint 3 is the model's, keypoint 4 is added
    np.testing.assert_array_equal(s["model + mutual NN without depth"], [5, -1, -1, 7, 9])
    np.testing.assert_array_equal(s["model, label-correct only"], [5, -1, -1, -1, -1])
    np.testing.assert_array_equal(s["mutual NN, label-correct only"], [5, 6, -1, 8, -1])
    c = mod.label_classes(model, gt)   # keypoint 0 correct, 3 matched to 7 instead of 8
    assert [np.nonzero(v)[0].tolist() for v in c.values()] == [[0], [], [3], []]
    c = mod.label_classes(mnn, gt)
    assert [np.nonzero(v)[0].tolist() for v in c.values()] == [[0, 1, 3], [4], [], [2]]
    for m in s.values():   # every set stays one-to-one
        assert len(set(m[m >= 0])) == int((m >= 0).sum())
    with pytest.raises(argparse.ArgumentTypeError):
        mod.gap_range("5-1")


def test_rotation_diagnosis_geometry():
    """Epipolar distances and the toward-the-prior component on exact cases."""
    mod = load_script("rotation_diagnosis")
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 0.1                                  # sideways motion: horizontal epipolar lines
    k0 = np.array([[100.0, 50], [300, 200]])
    k1 = k0 + np.array([[-20.0, 0], [-5, 3]])      # the second is 3 px off its line
    np.testing.assert_allclose(mod.epipolar_px(k0, k1, K, K, T), [0, 3], atol=1e-9)
    R_gt = np.asarray(mod.geometry.so3_exp(np.array([0.0, 0.1, 0.0])), np.float64)
    err = lambda v: np.asarray(mod.geometry.so3_exp(np.array(v)), np.float64) @ R_gt
    R_prior = err([np.radians(1.0), 0, 0])         # 1 deg about x
    assert mod.along_axis_deg(err([np.radians(0.3), 0, 0]), R_gt, R_prior) == pytest.approx(0.3, abs=1e-4)
    assert mod.along_axis_deg(err([0, 0, np.radians(0.5)]), R_gt, R_prior) == pytest.approx(0.0, abs=1e-4)


@pytest.mark.slow
def test_protocol_factors_counts_are_consistent(shared_data, tmp_path):
    """Two real TUM pairs through every (keypoints, labels, rule, method) cell: the either-side
    rule only removes FPs (TP and FN are the rule's to keep), and the printed path starts at
    the project protocol and ends at the standard one."""
    data = shared_data / "tum_fr1_rpy"
    if not (data / "associated.txt").is_file():
        pytest.skip(f"the TUM sample is not in {data}")
    mod = load_script("protocol_factors")
    out = tmp_path / "pf"
    assert mod.main(["--data-root", str(data), "--test-frames", "0:40", "--pairs", "gaps", "--limit", "2",
                     "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]) == 0
    counts = {tuple(k.split("|")): v for k, v in json.loads((out / "factors.json").read_text())["counts"].items()}
    for (kp, lb, rule, m), (tp, fp, fn) in counts.items():
        if rule == "either":
            tp_a, fp_a, fn_a = counts[kp, lb, "a_only", m]
            assert tp == tp_a and fn == fn_a and fp <= fp_a, (kp, lb, m)
    assert any(v[0] > 0 for v in counts.values())
    md = (out / "factors.md").read_text()
    assert "| project (NMS 4 + fill" in md and "| + no NMS = standard |" in md


def test_ckpt_variant_changes_only_inference_settings(tmp_path, capsys):
    """benchmarks/ckpt_variant.py: the copy loads with the new settings and the same weights;
    the assignment prior is switched off by dropping its parameter; anything that would change
    what the weights mean, and an existing destination, are refused."""
    import jaxglue

    mod = load_script("ckpt_variant")
    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, keypoint_encoder_layers=(16,),
                                assignment_prior=True)
    src = jaxglue.save(jaxglue.init(cfg, 0), tmp_path / "src")
    assert mod.main([str(src), str(tmp_path / "v"), "--set", "sinkhorn_tolerance=0",
                     "--set", "assignment_prior=false", "--set", "match_threshold=0.4"]) == 0
    a, b = jaxglue.load(src), jaxglue.load(tmp_path / "v")
    assert (b.config.sinkhorn_tolerance, b.config.match_threshold, b.config.assignment_prior) == (0.0, 0.4, False)
    assert set(a.variables["params"]) - set(b.variables["params"]) == {"log_assignment_prior"}
    from jaxglue.checkpoint import read_metadata
    assert read_metadata(tmp_path / "v")["extra"]["variant_of"]["changed"]["match_threshold"] == 0.4
    np.testing.assert_array_equal(a.variables["params"]["final_proj"]["kernel"],
                                  b.variables["params"]["final_proj"]["kernel"])
    assert mod.main([str(src), str(tmp_path / "v"), "--set", "match_threshold=0.3"]) == 2      # exists
    assert mod.main([str(src), str(tmp_path / "w"), "--set", "layers=3"]) == 2                 # not inference
    assert mod.main([str(src), str(tmp_path / "w"), "--set", "assignment_prior=true"]) == 2
    assert not (tmp_path / "w").exists()
    assert "refusing to overwrite" in capsys.readouterr().err


def test_average_ckpts_is_the_leafwise_mean_and_refuses_other_architectures(tmp_path, capsys):
    """benchmarks/average_ckpts.py: every weight of the result is the mean of the sources';
    sources may differ in inference settings (the first one's are kept), not in architecture."""
    import dataclasses

    import jax
    import jaxglue

    mod = load_script("average_ckpts")
    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, keypoint_encoder_layers=(16,))
    a = jaxglue.save(jaxglue.init(cfg, 0), tmp_path / "a")
    b = jaxglue.save(jaxglue.init(dataclasses.replace(cfg, match_threshold=0.3), 1), tmp_path / "b")
    assert mod.main([str(a), str(b), str(tmp_path / "m")]) == 0
    pa, pb, pm = (jaxglue.load(tmp_path / n, compute_dtype=None) for n in "abm")
    for x, y, m in zip(*(jax.tree.leaves(p.variables) for p in (pa, pb, pm))):
        np.testing.assert_allclose(m, (np.asarray(x) + np.asarray(y)) / 2, rtol=1e-6, atol=1e-7)
    assert pm.config == pa.config
    from jaxglue.checkpoint import read_metadata
    assert read_metadata(tmp_path / "m")["extra"]["average_of"] == [str(a), str(b)]
    wide = jaxglue.save(jaxglue.init(dataclasses.replace(cfg, model_dim=16), 2), tmp_path / "wide")
    assert mod.main([str(a), str(wide), str(tmp_path / "w")]) == 2           # another architecture
    assert mod.main([str(a), str(b), str(tmp_path / "m")]) == 2              # exists
    assert mod.main([str(a), str(tmp_path / "w")]) == 2                      # one source
    assert not (tmp_path / "w").exists()
    err = capsys.readouterr().err
    assert "model_dim" in err and "refusing to overwrite" in err


def test_recall_at_precision_interpolates_the_models_curve(tmp_path, capsys):
    """The baseline's precision 0.8 lies between the model's curve points (P 0.6, R 0.9) and
    (P 1.0, R 0.5), so the recall there is 0.7; a model below it everywhere says so."""
    mod = load_script("recall_at_precision")
    T = 20
    res = {"pairs": 2, "methods": {"mutual NN": {"precision": 0.8, "recall": 0.8}},
           "f1_curve": {"m": {"precision": [0.6] + [1.0] * (T - 1), "recall": [0.9] + [0.5] * (T - 1)},
                        "low": {"precision": [0.2] * T, "recall": [0.2] * T}}}
    (tmp_path / "results.json").write_text(json.dumps(res))
    assert mod.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "mutual NN: P 80.0 R 80.0" in out
    assert "m: recall 70.0 at precision 80.0 (interpolated; -10.0 vs mutual NN)" in out
    assert "low: recall nan at precision 80.0 (not reached" in out
    assert mod.main([str(tmp_path), "--baseline", "nope"]) == 1
    assert mod.main([str(tmp_path / "missing")]) == 1


def test_paired_f1_pools_counts_over_the_common_pairs(tmp_path, capsys):
    """benchmarks/paired_f1.py: pooled F1 over the pairs both files hold (a resized name's @WxH
    ignored), a row without prior levels used at every level, and an interval around the
    difference that holds it; a missing method is named."""
    mod = load_script("paired_f1")

    def write(path, rows):
        path.write_text("".join(json.dumps({"name": n, "methods": m}) + "\n" for n, m in rows))

    a_rows = [(f"s/{k:03d}", {"m": {"levels": {"1deg/1cm": [8, 1, 1], "2deg/4cm": [6, 2, 2]}}}) for k in range(30)]
    b_rows = [(f"s/{k:03d}@320x240", {"mutual NN": {"levels": {"1deg/1cm": [6, 2, 2]}}}) for k in range(1, 31)]
    write(tmp_path / "a.jsonl", a_rows)
    write(tmp_path / "b.jsonl", b_rows)
    mod.main([f"{tmp_path / 'a.jsonl'}:m", f"{tmp_path / 'b.jsonl'}:mutual NN", "--resamples", "200"])
    out = capsys.readouterr().out
    assert out.startswith("29 common pairs, level 1deg/1cm: A 88.9, B 75.0, A - B +13.9 [+13.9, +13.9]")
    mod.main([f"{tmp_path / 'a.jsonl'}:m", f"{tmp_path / 'b.jsonl'}:mutual NN", "--level", "2deg/4cm"])
    assert "A 75.0, B 75.0, A - B +0.0" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no method 'x'"):
        mod.main([f"{tmp_path / 'a.jsonl'}:x", f"{tmp_path / 'b.jsonl'}:mutual NN"])


def test_duplicate_order_compares_the_same_features_in_two_row_orders(shared_data):
    """research/duplicate_order.py: cv2.SIFT_create(N)'s order holds extract's (position,
    descriptor) rows (up to a tie at the N-th response), with the duplicates elsewhere."""
    from jaxglue.data import read_tum
    from jaxglue.features import FeatureConfig, extract

    if not (shared_data / "tum_fr1_rpy").is_dir():
        pytest.skip(f"{shared_data / 'tum_fr1_rpy'} not found")
    mod = load_script("duplicate_order")
    img = read_tum(shared_data / "tum_fr1_rpy")[0].image(5)
    a, b = extract(img, FeatureConfig(nms_radius=0)), mod.opencv_order(img, 512)

    def rows(f):
        return {tuple(np.round(np.r_[p, d], 4)) for p, d in zip(f.kpts, f.desc)}

    assert len(a.kpts) == len(b.kpts) == 512 and len(rows(a) & rows(b)) >= 511
    same_index = np.all(a.kpts == b.kpts, 1) & np.all(np.abs(a.desc - b.desc) < 1e-5, 1)
    assert 0.5 * len(a.kpts) < same_index.sum() < len(a.kpts)   # the duplicates moved, the rest did not
    dup = len(b.kpts) - len(np.unique(b.kpts, axis=0))
    assert len(a.kpts) - same_index.sum() <= 2 * dup + 1


def test_ab_versions_names_a_bad_old_version(tmp_path):
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "ab_versions.py"
    for old, says in (("no-such-revision-xyz", "is neither a folder nor a git revision"),
                      (str(tmp_path), "holds no jaxglue package")):
        r = subprocess.run([sys.executable, str(script), "--old", old], capture_output=True, text=True, timeout=120)
        assert r.returncode != 0 and f"--old: {old}" in r.stderr + r.stdout and says in r.stderr + r.stdout
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--old: required" in r.stderr
