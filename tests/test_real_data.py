"""Real-data pieces: GT pose refinement, keypoint-depth priors, the score convention, and the
real training sequences of ../shared/data (TUM fr1/rpy full, HoloLens in ETH3D layout)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jaxglue
from jaxglue import geometry as g
from jaxglue import groundtruth as GT
from jaxglue.data import read_eth3d, read_tum
from jaxglue.data.motion import gt_relative_pose, pose_with_error
from jaxglue.data.pairs import frame_splits
from jaxglue.estimation import rotation_error_deg
from jaxglue.features import FeatureConfig, extract
from jaxglue.baselines import mutual_nearest_neighbour

K = np.array([[520.0, 0, 319.5], [0, 520.0, 239.5], [0, 0, 1]])


def _scene(rng, n=300):
    """Points in front of camera 0, the true motion, and exact correspondences."""
    uv0 = rng.uniform([20, 20], [620, 460], (n, 2))
    z0 = rng.uniform(1.0, 4.0, n)
    T = np.eye(4)
    T[:3, :3] = np.asarray(g.so3_exp(np.array([0.02, -0.05, 0.01])), np.float64)
    T[:3, 3] = [0.05, -0.02, 0.03]
    X0 = np.concatenate([(uv0 - K[:2, 2]) / K[0, 0], np.ones((n, 1))], 1) * z0[:, None]
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    uv1 = X1[:, :2] / X1[:, 2:] * K[0, 0] + K[:2, 2]
    return uv0.astype(np.float32), z0.astype(np.float32), uv1.astype(np.float32), T


def test_refinement_recovers_the_true_pose_from_a_wrong_gt(rng):
    uv0, z0, uv1, T_true = _scene(rng)
    uv1n = uv1 + rng.normal(0, 0.5, uv1.shape).astype(np.float32)  # keypoint noise
    m0 = np.arange(len(uv0))
    m0[:40] = rng.permutation(len(uv0))[:40]                         # some wrong candidates
    T_gt = pose_with_error(T_true, 1.0, 0.01, rng)                     # mocap-like GT error
    ref = GT.refine_relative_pose(uv0, z0, uv1n, m0, K, K, T_gt)
    assert ref.accepted and ref.inliers > 200
    assert rotation_error_deg(ref.T_01[:3, :3], T_true[:3, :3]) < 0.1
    assert np.linalg.norm(ref.T_01[:3, 3] - T_true[:3, 3]) < 0.005
    assert ref.err_after < 1.0 < ref.err_before


def test_refinement_keeps_the_gt_when_it_cannot_be_trusted(rng):
    uv0, z0, uv1, T_true = _scene(rng)
    m0 = np.arange(len(uv0))
    # the GT is 4 degrees off: the correspondences disagree with it by ~36 px, beyond the search
    far = GT.refine_relative_pose(uv0, z0, uv1, m0, K, K, pose_with_error(T_true, 4.0, 0.0, rng))
    assert not far.accepted and "near the GT" in far.reason
    # a correction larger than max_rot_deg is refused, the GT is returned unchanged
    T_gt = pose_with_error(T_true, 1.5, 0.0, rng)
    strict = GT.refine_relative_pose(uv0, z0, uv1, m0, K, K, T_gt, GT.RefineConfig(max_rot_deg=0.5))
    assert not strict.accepted and np.array_equal(strict.T_01, T_gt)
    few = GT.refine_relative_pose(uv0, np.zeros_like(z0), uv1, m0, K, K, T_true)  # no depth
    assert not few.accepted and "candidates" in few.reason
    with pytest.raises(ValueError, match="matches0"):
        GT.refine_relative_pose(uv0, z0, uv1, m0[:5], K, K, T_true)


def test_keypoint_depth_prior_equals_the_depth_map_prior(rng):
    depth_A = rng.uniform(1, 3, (48, 64)).astype(np.float32)
    depth_B = rng.uniform(1, 3, (48, 64)).astype(np.float32)
    depth_A[:10] = 0  # invalid rows: uninformative prior rows
    kA = rng.integers(0, [64, 48], (30, 2)).astype(np.float32)  # pixel centres: nearest = bilinear
    kB = rng.integers(0, [64, 48], (25, 2)).astype(np.float32)
    T = pose_with_error(np.eye(4), 3.0, 0.05, rng)
    ref = jaxglue.prior_from_depth(kA, kB, depth_A, depth_B, K, K, T, depth_mode="nearest")
    zA = depth_A[kA[:, 1].astype(int), kA[:, 0].astype(int)]
    zB = depth_B[kB[:, 1].astype(int), kB[:, 0].astype(int)]
    pr = jaxglue.prior.prior_from_keypoint_depth(kA, zA, kB, zB, K, K, T, (48, 64), (48, 64))
    for name in jaxglue.Prior._fields:  # every field (both have no line metric) and the distances
        a, b = getattr(pr, name), getattr(ref, name)
        assert (a is None) == (b is None), name
        if a is not None:
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7, err_msg=name)
    np.testing.assert_allclose(pr.d2_AB, ref.d2_AB, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(pr.d2_BA, ref.d2_BA, rtol=1e-5, atol=1e-7)
    assert not np.asarray(pr.valid_A).all() and np.asarray(pr.valid_A).any()
    only_A = jaxglue.prior.prior_from_keypoint_depth(kA, zA, kB, None, K, K, T, (48, 64), (48, 64))
    assert not np.asarray(only_A.valid_B).any()
    with pytest.raises(ValueError, match="z_A"):
        jaxglue.prior.prior_from_keypoint_depth(kA, zA[:3], kB, zB, K, K, T, (48, 64), (48, 64))
    with pytest.raises(ValueError, match="z_A / z_B"):
        jaxglue.prior.prior_from_keypoint_depth(kA, -zA, kB, zB, K, K, T, (48, 64), (48, 64))


def test_score_convention_is_one_thing(rng):
    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=32, sinkhorn_iterations=10)
    assert cfg.keypoint_scores == "ignored"
    kA, kB = rng.uniform(0, 60, (20, 2)), rng.uniform(0, 60, (22, 2))
    dA, dB = rng.normal(size=(20, 32)), rng.normal(size=(22, 32))
    p = jaxglue.init(cfg, 1)
    a = jaxglue.match(p, (kA, kB), (dA, dB), image_size=(64, 64), return_log_assignment=True)
    b = jaxglue.match(p, (kA, kB), (dA, dB), image_size=(64, 64), scores=(rng.uniform(size=20), rng.uniform(size=22)),
                      return_log_assignment=True)
    np.testing.assert_array_equal(a.log_assignment, b.log_assignment)  # ignored: scores do not matter
    det = jaxglue.init(dataclasses.replace(cfg, keypoint_scores="detector"), 1)
    with pytest.raises(ValueError, match="scores: this model was trained with detector scores"):
        jaxglue.match(det, (kA, kB), (dA, dB), image_size=(64, 64))
    c = jaxglue.match(det, (kA, kB), (dA, dB), image_size=(64, 64), scores=(np.zeros(20), np.zeros(22)),
                      return_log_assignment=True)
    assert not np.allclose(c.log_assignment, a.log_assignment)  # detector: the scores are inputs
    # a config written before the field existed was trained on detector scores
    old = dataclasses.asdict(cfg)
    del old["keypoint_scores"]
    assert jaxglue.MatcherConfig.from_dict(old).keypoint_scores == "detector"
    with pytest.raises(ValueError, match="keypoint_scores"):
        dataclasses.replace(cfg, keypoint_scores="response")


# ----------------------------------------------------------------------------- real sequences

@pytest.fixture(scope="module")
def tum_full():
    from conftest import shared_data_dir

    d = shared_data_dir() / "tum_fr1_rpy_full"
    if not d.is_dir():
        pytest.skip(f"real TUM sequence not found at {d}")
    return read_tum(d)[0]


@pytest.fixture(scope="module")
def hololens():
    from conftest import shared_data_dir

    d = shared_data_dir() / "hololens_000"
    if not d.is_dir():
        pytest.skip(f"HoloLens sequence not found at {d}")
    return read_eth3d(d)[0]


def test_real_training_sequences_load(tum_full, hololens):
    assert len(tum_full) == 694 and tum_full.image_size == (480, 640) and tum_full.dist is not None
    assert tum_full.frames[0].image.suffix == ".jpg" and tum_full.image(0).shape == (480, 640)
    # the test frames 450-539 are exactly the 90-frame tum_fr1_rpy sample (by timestamp)
    assert abs(tum_full.frames[450].timestamp - 1305031245.161721) < 1e-6
    assert abs(tum_full.frames[539].timestamp - 1305031248.461674) < 1e-6
    assert len(hololens) == 373 and hololens.image_size == (360, 540) and hololens.imu is None
    assert all(f.pose is not None for f in hololens.frames)
    d = hololens.depth(0)
    assert d.shape == (360, 540) and 0.3 < np.median(d[d > 0]) < 5
    assert frame_splits(len(hololens))["test"] == ((298, 373),)


def test_refinement_on_real_tum_pairs_lowers_the_reprojection_error(tum_full):
    cfg = FeatureConfig(max_keypoints=512)
    accepted = 0
    for i, j in ((100, 103), (200, 205), (600, 603)):
        fa, fb = extract(tum_full.image(i), cfg), extract(tum_full.image(j), cfg)
        da = tum_full.depth(i)
        za = da[np.round(fa.kpts[:, 1]).astype(int).clip(0, 479), np.round(fa.kpts[:, 0]).astype(int).clip(0, 639)]
        T = gt_relative_pose(tum_full, i, j)
        ref = GT.refine_relative_pose(fa.kpts, za, fb.kpts, mutual_nearest_neighbour(fa.desc, fb.desc),
                                      tum_full.K, tum_full.K, T)
        if ref.accepted:
            accepted += 1
            assert ref.err_after < ref.err_before
            assert rotation_error_deg(ref.T_01[:3, :3], T[:3, :3]) < 2.0
    assert accepted >= 2


# ----------------------------------------------------------------------------- shipped weights

def test_shipped_model_loads_and_fits_the_size_budget():
    """"pretrained" is the cross-scene recipe trained on both rooms (sift-fast-syn); the model it
    named before stays loadable as sift-prior-l2 (4-px NMS keypoints, point priors)."""
    from jaxglue import checkpoint

    folder = checkpoint.resolve("pretrained")
    assert folder == checkpoint.resolve("sift-fast-syn")
    size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    assert size < 15e6, size
    params = jaxglue.load("pretrained")
    c = params.config
    assert (c.descriptor_dim, c.layers, c.attention, c.keypoint_scores) == (128, 2, "probabilistic", "ignored")
    data = checkpoint.read_metadata("pretrained")["extra"]["configs"]["data"]
    assert data["dataset"] == "tum,eth3d,synthetic" and data["nms_radius"] == 0.0  # raw keypoints, both rooms
    assert checkpoint.trained_with_prior_covariance("pretrained")   # evaluate.py / the tracker follow this
    old = checkpoint.read_metadata("sift-prior-l2")["extra"]["configs"]["data"]
    assert old["dataset"] == "tum,eth3d" and not checkpoint.trained_with_prior_covariance("sift-prior-l2")
    with pytest.raises(ValueError, match="no checkpoint folder"):
        jaxglue.load("pretrained-nonexistent")


def test_shipped_orb_model_loads_and_fits_the_size_budget():
    from jaxglue import checkpoint

    folder = checkpoint.resolve("orb-prior-l2")
    assert sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) < 15e6
    c = jaxglue.load("orb-prior-l2").config
    assert (c.descriptor_dim, c.layers, c.attention, c.match_threshold) == (256, 2, "probabilistic", 0.4)
    assert checkpoint.read_metadata("orb-prior-l2")["extra"]["configs"]["data"]["extractor"] == "orb"


def _tum_sample_counts(shared_data, name: str, fcfg: FeatureConfig, pose_cov=None, two_pass: bool = False):
    """(with prior, prior=None, mutual NN) match counts of the shipped model `name` on five pairs
    of the TUM sample (test frames, never trained on), labelled with the refined GT pose as in the
    evaluation, at a 1 deg / 1 cm prior error: the README's quick start (`pose_cov`: the prior
    states that covariance). `two_pass`: also the counts of jaxglue.match_two_pass (no motion
    estimate) and each pair's median distance (px) of GT matches to the lines of its F."""
    from jaxglue.metrics import MatchCounts, match_counts

    seq = read_tum(shared_data / "tum_fr1_rpy")[0]
    params = jaxglue.load(name)
    model, blind, mnn, two = MatchCounts(0, 0, 0), MatchCounts(0, 0, 0), MatchCounts(0, 0, 0), MatchCounts(0, 0, 0)
    line_px = []
    rng = np.random.default_rng(0)
    for i, j in ((5, 6), (20, 23), (40, 45), (60, 62), (75, 80)):
        fa, fb = extract(seq.image(i), fcfg), extract(seq.image(j), fcfg)
        da, db = seq.depth(i), seq.depth(j)
        T = gt_relative_pose(seq, i, j)
        za = np.asarray(g.sample_depth(da, fa.kpts, "nearest")[0])
        m_nn = mutual_nearest_neighbour(fa.desc, fb.desc)
        T = GT.refine_relative_pose(fa.kpts, za, fb.kpts, m_nn, seq.K, seq.K, T).T_01
        gt = GT.gt_from_depth(fa.kpts, fb.kpts, da, db, seq.K, seq.K, T)
        prior = jaxglue.prior_from_depth(fa.kpts, fb.kpts, da, db, seq.K, seq.K, pose_with_error(T, 1.0, 0.01, rng),
                                         pose_cov=pose_cov)
        r = jaxglue.match(params, (fa.kpts, fb.kpts), (fa.desc, fb.desc), prior, image_size=seq.image_size)
        model = model + match_counts(r.matches0, gt.matches0)
        # the IMU lost: trained with prior dropout, the model still beats descriptor matching
        r = jaxglue.match(params, (fa.kpts, fb.kpts), (fa.desc, fb.desc), None, image_size=seq.image_size)
        blind = blind + match_counts(r.matches0, gt.matches0)
        mnn = mnn + match_counts(m_nn, gt.matches0)
        if two_pass:
            r, info = jaxglue.match_two_pass(params, (fa.kpts, fb.kpts), (fa.desc, fb.desc), image_size=seq.image_size)
            assert info.second_pass, info.reason
            two = two + match_counts(r.matches0, gt.matches0)
            ok = gt.matches0 >= 0
            lines = np.concatenate([fa.kpts[ok], np.ones((ok.sum(), 1))], 1) @ info.F_AB.T
            pb = fb.kpts[gt.matches0[ok]]
            line_px.append(float(np.median(np.abs(np.sum(lines[:, :2] * pb, 1) + lines[:, 2])
                                           / np.linalg.norm(lines[:, :2], axis=1))))
    if two_pass:
        return model, blind, mnn, two, line_px
    return model, blind, mnn


def test_shipped_nms_model_matches_real_pairs_better_than_mutual_nn(shared_data):
    """sift-prior-l2 ("pretrained" until 2026-12-24) on the 4-px NMS keypoints it was trained on."""
    model, blind, mnn = _tum_sample_counts(shared_data, "sift-prior-l2", FeatureConfig())
    assert model.f1 > mnn.f1 and model.recall > mnn.recall, (model, mnn)
    assert blind.f1 > mnn.f1 and blind.precision > mnn.precision, (blind, mnn)


def test_shipped_orb_model_matches_real_pairs_better_than_mutual_nn(shared_data):
    model, blind, mnn = _tum_sample_counts(shared_data, "orb-prior-l2", FeatureConfig(extractor="orb"))
    assert model.f1 > mnn.f1 + 0.05 and model.recall > mnn.recall, (model, mnn)
    assert blind.f1 > mnn.f1, (blind, mnn)


# sift-fast-syn (the newest, for CPUs without bf16 units) in the default suite, the others (~13 s each) in the slow one
_ROOMS, _ROOMS_SYN = "tum,eth3d", "tum,eth3d,synthetic"


@pytest.mark.parametrize("name, skip, scales, width, dataset", [
    pytest.param("sift-cov-ap", False, None, 256, _ROOMS, marks=pytest.mark.slow),
    pytest.param("sift-homog-skip", True, None, 256, _ROOMS, marks=pytest.mark.slow),
    pytest.param("sift-scales", True, "0.5,2", 256, _ROOMS, marks=pytest.mark.slow),
    pytest.param("sift-fast", True, "0.5,2", 128, _ROOMS, marks=pytest.mark.slow),
    ("sift-fast-syn", True, "0.5,2", 128, _ROOMS_SYN)])
def test_shipped_cross_scene_recipe_models_load_and_beat_mutual_nn_on_raw_keypoints(shared_data, name, skip,
                                                                                     scales, width, dataset):
    """sift-cov-ap: raw SIFT top-N, a prior that states its covariance, the prior in the
    assignment scores; sift-homog-skip: the same after homography pre-training, with the
    descriptor skip; sift-scales: sift-homog-skip fine-tuned at three training resolutions;
    sift-fast: that recipe at model_dim 128; sift-fast-syn: sift-fast fine-tuned with the
    random-camera synthetic world. On the TUM sample (test frames) each beats mutual NN with and
    without its prior."""
    from jaxglue import checkpoint
    from jaxglue.uncertainty import pose_covariance_for_error

    folder = checkpoint.resolve(name)
    assert sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) < 15e6
    c = jaxglue.load(name).config
    assert (c.descriptor_dim, c.layers, c.assignment_prior, c.descriptor_skip, c.match_threshold) == (128, 2, True, skip, 0.5)
    data = checkpoint.read_metadata(name)["extra"]["configs"]["data"]
    assert data["nms_radius"] == 0.0 and data["prior_covariance"] and data["dataset"] == dataset
    assert data.get("train_scales") == scales, data.get("train_scales")
    assert c.model_dim == width, c.model_dim
    if "synthetic" in dataset:   # the camera variety: each synthetic sequence its own camera
        assert data["synthetic_random_camera"] and data["synthetic_max_pairs"] > 0, data
    model, blind, mnn = _tum_sample_counts(shared_data, name, FeatureConfig(nms_radius=0.0),
                                           pose_cov=pose_covariance_for_error(1.0, 0.01))
    assert model.f1 > mnn.f1 + 0.05 and model.recall > mnn.recall, (model, mnn)
    assert blind.f1 > mnn.f1, (blind, mnn)


def test_two_passes_without_a_motion_estimate_beat_one_pass_and_mutual_nn(shared_data):
    """jaxglue.match_two_pass on the TUM sample's real pairs (test frames): the F it fits to the
    first pass's matches holds the GT matches within ~1 px of their lines, and the second pass,
    with nothing but keypoints and descriptors, beats prior=None and mutual NN."""
    model, blind, mnn, two, line_px = _tum_sample_counts(shared_data, "sift-homog-skip", FeatureConfig(nms_radius=0.0),
                                                         two_pass=True)
    assert max(line_px) < 1.5, line_px
    # measured: F1 0.820 vs 0.803, recall 0.889 vs 0.821 (these labels count every wrong match as
    # an FP; on the 200 TUM test pairs under the standard protocol it is 88.1 vs 84.2)
    assert two.f1 > blind.f1 + 0.01 and two.recall > blind.recall + 0.05, (two, blind)
    assert two.f1 > mnn.f1 + 0.05, (two, mnn)


def test_raw_sift_top_n_on_real_frames_is_every_detection_s_top_n(shared_data):
    """extract(nms_radius=0) lets SIFT keep its top-N before describing; on real frames of both
    rooms (many second orientations at equal response) it returns what describing every
    detection and keeping the stable top-N returns, row for row."""
    import cv2

    for seq in (read_tum(shared_data / "tum_fr1_rpy")[0], read_eth3d(shared_data / "hololens_000")[0]):
        for i in (0, len(seq) // 2):
            img = seq.image(i)
            kps, desc = cv2.SIFT_create().detectAndCompute(img, None)
            pts = np.array([k.pt for k in kps], np.float32)
            order = np.argsort(-np.array([k.response for k in kps], np.float32), kind="stable")[:512]
            f = extract(img, FeatureConfig(nms_radius=0.0))
            np.testing.assert_array_equal(f.kpts, pts[order])
            np.testing.assert_allclose(f.desc, desc[order] / np.linalg.norm(desc[order], axis=1, keepdims=True),
                                       atol=1e-6)
