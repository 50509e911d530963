"""The synthetic world, GT matches, features, overlap and pair mining (one short sequence)."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from jaxglue import features as F
from jaxglue import geometry as g
from jaxglue import groundtruth as GT
from jaxglue.data import motion, read_eth3d
from jaxglue.data import synthetic as S
from jaxglue.data.pairs import (PairConfig, PairDataset, frame_splits, projection_dist, save_gt,
                                load_gt, split_sequences)
from jaxglue.geometry import overlap_score
from jaxglue.data.splits import DataConfig
from jaxglue.losses import projection_positives

# ideal images (no camera effects): the photometric-consistency test below needs them
CFG = S.SyntheticConfig(sequences=1, duration_s=1.0, imu_noise=None, photometric=None, seed=3)


@pytest.fixture(scope="module")
def syn_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    return S.generate(out, CFG)[0]


@pytest.fixture(scope="module")
def seq(syn_dir):
    return read_eth3d(syn_dir)[0]


def test_layout_and_reader(seq, syn_dir):
    for name in ("rgb.txt", "depth.txt", "associated.txt", "calibration.txt", "groundtruth.txt",
                 "imu.txt", "camera_imu_extrinsics.txt", "gravity.txt"):
        assert (syn_dir / name).is_file(), name
    assert len(seq) == 30 and seq.image_size == (480, 640)
    assert seq.imu is not None and np.allclose(np.diff(seq.imu.t), 1 / 200, atol=1e-6)
    np.testing.assert_allclose(seq.gravity_world, [0, 0, -9.81])
    assert not np.allclose(seq.T_cam_to_imu, np.eye(4))  # a real extrinsic is exercised
    d = seq.depth(0)
    assert d.min() > 0.2 and d.max() < 13  # closed room: every pixel has depth


def test_deterministic(tmp_path, syn_dir):
    again = S.generate(tmp_path, CFG)[0]
    for name in ("imu.txt", "groundtruth.txt", f"rgb/{sorted(p.name for p in (syn_dir / 'rgb').iterdir())[7]}"):
        h = [hashlib.sha1((p / name).read_bytes()).hexdigest() for p in (syn_dir, again)]
        assert h[0] == h[1], name


def test_textures_give_hundreds_of_keypoints(seq):
    sift = cv2.SIFT_create()
    counts = [len(sift.detect(seq.image(k), None)) for k in (0, 14, 29)]
    assert min(counts) > 300, counts  # measured ~1100-1500 at seed 0


def warp_photo_error(seq, i: int, j: int, T: np.ndarray, margin: int = 10) -> float:
    """Median |intensity| difference of a 5-px grid of frame i warped into frame j with frame
    i's depth and the relative pose T (grey levels; ~noise when depth, K and T agree)."""
    h, w = seq.image_size
    img_i, img_j = seq.image(i).astype(np.float32), seq.image(j).astype(np.float32)
    vv, uu = np.mgrid[margin:h - margin:5, margin:w - margin:5]
    kp = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32)
    q, ok = g.warp_points(kp, seq.depth(i), seq.K, seq.K, T, depth_mode="nearest")
    q, ok = np.asarray(q), np.asarray(ok)
    ins = ok & (q[:, 0] > 1) & (q[:, 0] < w - 2) & (q[:, 1] > 1) & (q[:, 1] < h - 2)
    src = img_i[kp[ins, 1].astype(int), kp[ins, 0].astype(int)]
    dst = cv2.remap(img_j, q[ins, 0][None], q[ins, 1][None], cv2.INTER_LINEAR)[0]
    return float(np.median(np.abs(src - dst)))


def test_depth_and_pose_are_consistent(seq):
    """Warping frame 0 into frame 4 with depth + GT pose lands on the same intensities."""
    T = motion.gt_relative_pose(seq, 0, 4)
    good, wrong = warp_photo_error(seq, 0, 4, T), warp_photo_error(seq, 0, 4, np.linalg.inv(T))
    assert good < 3.0 and good < 0.3 * wrong, (good, wrong)


def test_noise_free_imu_reproduces_gt_motion(seq):
    for gap in (1, 5, 15, 29):
        e_R, e_t = g.pose_error(motion.imu_relative_pose(seq, 0, gap), motion.gt_relative_pose(seq, 0, gap))
        # float32 preintegration; measured 5e-5 deg and < 0.1 mm up to 1 s
        assert float(e_R) < 2e-3 and float(e_t) < 5e-4, (gap, float(e_R), float(e_t))


def test_synthesised_imu_from_gt(seq):
    s2 = motion.synthesize_imu(seq, rate=200.0)
    e_R, e_t = g.pose_error(motion.imu_relative_pose(s2, 2, 12), motion.gt_relative_pose(s2, 2, 12))
    assert float(e_R) < 0.2 and float(e_t) < 0.01, (float(e_R), float(e_t))


def test_perturbed_pose_statistics(rng):
    errs = np.array([[float(x) for x in g.pose_error(motion.perturbed_relative_pose(np.eye(4), 2.0, rng), np.eye(4))]
                     for _ in range(400)])
    # sigma = 0.01 * 2 s per axis: |t| ~ chi(3) * 0.02 m, mean 0.032 m
    assert 0.025 < errs[:, 1].mean() < 0.039
    assert 1.4 < errs[:, 0].mean() < 2.2  # degrees (0.02 rad per axis)


# ----------------------------------------------------------------------------- ground truth

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def test_gt_identity_and_translation_of_a_plane(rng):
    depth = np.full((480, 640), 2.0, np.float32)
    kp = rng.uniform([20, 20], [620, 460], (200, 2)).astype(np.float32)
    kp = kp[F.nms(kp, np.ones(len(kp)), 8.0)]
    gt = GT.gt_from_depth(kp, kp, depth, depth, K, K, np.eye(4))
    np.testing.assert_array_equal(gt.matches0, np.arange(len(kp)))
    # fronto-parallel plane, camera moves 10 cm right: points move -25 px in x
    T = np.eye(4)
    T[0, 3] = -0.1
    moved = kp + [-25.0, 0.0]
    inside = moved[:, 0] > 0
    kp1 = moved[inside]  # image 1 only has the keypoints that stay in view
    gt = GT.gt_from_depth(kp, kp1, depth, depth, K, K, T)
    np.testing.assert_array_equal(gt.matches0[inside], np.arange(inside.sum()))
    assert np.all(gt.matches0[~inside] == GT.UNMATCHED)  # leaves the image
    np.testing.assert_allclose(gt.dist[np.nonzero(inside)[0], np.arange(inside.sum())], 0, atol=1e-3)
    # symmetry: swapping the images transposes the assignment
    gts = GT.gt_from_depth(kp1, kp, depth, depth, K, K, np.linalg.inv(T))
    np.testing.assert_array_equal(gts.matches0, gt.matches1)


def test_gt_occluder_no_depth_and_between_thresholds():
    d0 = np.full((480, 640), 4.0, np.float32)
    d1 = d0.copy()
    d1[200:280, 280:360] = 1.0  # an occluder in front of the plane, in image 1 only
    kp0 = np.array([[320.0, 240.0], [100.0, 100.0], [500.0, 400.0], [50.0, 50.0]], np.float32)
    d0[50, 50] = 0.0  # no depth at keypoint 3
    kp1 = np.array([[320.0, 240.0], [100.0, 100.0], [504.0, 400.0]], np.float32)
    gt = GT.gt_from_depth(kp0, kp1, d0, d1, K, K, np.eye(4))
    assert gt.matches0[0] == GT.UNMATCHED  # occluded in image 1
    assert gt.matches0[1] == 1
    assert gt.matches0[2] == GT.IGNORE  # 4 px: between pos_th 3 and neg_th 5
    assert gt.matches0[3] == GT.IGNORE  # no depth: ignored, never "unmatched"


def _plane_pair(rng, n=60):
    """Keypoints on a plane 2 m away seen from two cameras 10 cm apart with a small rotation,
    with image 1's keypoints the true projections (index j = index i), then shuffled."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.01, -0.03, 0.02]))[0]
    T[:3, 3] = [-0.1, 0.02, 0.01]
    depth = np.full((480, 640), 2.0, np.float32)
    # the same plane in camera 1: n1 . X1 = 2 + n1 . t with n1 = R (0, 0, 1)
    n1 = T[:3, :3] @ [0.0, 0.0, 1.0]
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth1 = ((2.0 + n1 @ T[:3, 3]) / (rays @ n1)).astype(np.float32)
    kp0 = rng.uniform([40, 40], [600, 440], (4 * n, 2)).astype(np.float32)
    kp0 = kp0[F.nms(kp0, np.ones(len(kp0)), 30.0)][:n]
    w, _, ok = g.warp_points_with_depth(kp0, np.full(len(kp0), 2.0, np.float32), K, K, T)
    w = np.asarray(w)
    inside = np.asarray(ok) & (w[:, 0] > 0) & (w[:, 0] < 639) & (w[:, 1] > 0) & (w[:, 1] < 479)
    return kp0, w[inside].astype(np.float32), np.nonzero(inside)[0], depth, depth1, T


def test_epipolar_labels_without_depth_are_true_or_ignored(rng):
    kp0, kp1, src, depth, depth1, T = _plane_pair(rng)
    truth = np.full(len(kp0), GT.UNMATCHED)
    truth[src] = np.arange(len(src))                  # kp1[j] is the image of kp0[src[j]]
    # with depth everywhere the epipolar mode changes nothing
    a = GT.gt_from_depth(kp0, kp1, depth, depth1, K, K, T)
    b = GT.gt_from_depth(kp0, kp1, depth, depth1, K, K, T, epipolar=True)
    np.testing.assert_array_equal(a.matches0, b.matches0)
    np.testing.assert_array_equal(a.matches1, b.matches1)
    np.testing.assert_array_equal(a.dist, b.dist)
    np.testing.assert_array_equal(a.matches0, truth)
    # remove the depth of half the keypoints of image 0 and a third of image 1
    d0, d1 = depth.copy(), depth1.copy()
    no0 = rng.permutation(len(kp0))[: len(kp0) // 2]
    no1 = rng.permutation(len(kp1))[: len(kp1) // 3]
    for d, kp, idx in ((d0, kp0, no0), (d1, kp1, no1)):
        for x, y in np.round(kp[idx]).astype(int):
            d[y - 2:y + 3, x - 2:x + 3] = 0.0
    plain = GT.gt_from_depth(kp0, kp1, d0, d1, K, K, T)
    epi = GT.gt_from_depth(kp0, kp1, d0, d1, K, K, T, epipolar=True)
    assert np.all(plain.matches0[no0] == GT.IGNORE)    # SuperGlue's rule: no depth, no label
    pos = epi.matches0 >= 0
    np.testing.assert_array_equal(epi.matches0[pos], truth[pos])        # never a wrong partner
    assert np.all((epi.matches0 == truth) | (epi.matches0 == GT.IGNORE))
    gained = np.intersect1d(no0, np.nonzero(pos)[0])
    assert len(gained) >= len(no0) // 3, (len(gained), len(no0))       # many unambiguous ones
    # matches1 is the inverse of matches0
    j = epi.matches0[pos]
    np.testing.assert_array_equal(epi.matches1[j], np.nonzero(pos)[0])
    # a distance that needs a segment is kept for positives only (the loss's pull targets)
    ray = np.zeros_like(epi.dist, bool)
    ray[no0, :] = True
    ray[:, no1] = True
    keep = np.isfinite(epi.dist) & ray
    assert np.all(epi.matches0[np.nonzero(keep)[0]] == np.nonzero(keep)[1])
    np.testing.assert_allclose(epi.dist[gained, epi.matches0[gained]], 0.0, atol=0.01)
    np.testing.assert_allclose(epi.dist[pos, epi.matches0[pos]], 0.0, atol=0.01)
    with pytest.raises(ValueError, match="depth_range_m"):
        GT.gt_from_depth(kp0, kp1, d0, d1, K, K, T, epipolar=True, depth_range_m=(1.0, 0.5))


def test_epipolar_label_of_a_keypoint_that_leaves_the_view_is_unmatched():
    # identity rotation, 1 m sideways: a point 2 m away at x = 20 px lands at x = -230 px; its
    # ray over 0.3-100 m spans x = 20-5 ... 20-1667 px: outside image 1 except the far end
    T = np.eye(4)
    T[0, 3] = 1.0
    kp0 = np.array([[20.0, 240.0]], np.float32)
    kp1 = np.array([[600.0, 100.0]], np.float32)       # nothing near the segment
    d0 = np.zeros((480, 640), np.float32)
    depth = np.full((480, 640), 2.0, np.float32)
    gt = GT.gt_from_depth(kp0, kp1, d0, depth, K, K, T, epipolar=True)
    assert gt.matches0[0] == GT.UNMATCHED
    plain = GT.gt_from_depth(kp0, kp1, d0, depth, K, K, T)
    assert plain.matches0[0] == GT.IGNORE


def test_segment_distance_against_dense_sampling(rng):
    a, b = rng.uniform(0, 100, (7, 2)), rng.uniform(0, 100, (7, 2))
    b[0] = a[0]                                          # a degenerate segment is a point
    q = rng.uniform(-20, 120, (11, 2))
    s = np.linspace(0, 1, 20001)[:, None, None]
    pts = a[None] + s * (b - a)[None]                    # [S, 7, 2]
    ref = np.min(np.linalg.norm(pts[:, :, None, :] - q[None, None], axis=-1), 0)
    got = np.asarray(GT._segment_dist(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32),
                                      jnp.asarray(q, jnp.float32)))
    np.testing.assert_allclose(got, ref, atol=1e-2)


def test_pair_cache_keys_survive_new_fields_and_evaluation_keeps_depth_only_labels():
    from jaxglue.evaluation import data_config_for
    # the key every cache written before `epipolar_labels` existed was filed under
    assert PairConfig().key() == "d396946d05"
    assert PairConfig(epipolar_labels=True).key() != PairConfig().key()
    meta = {"extra": {"configs": {"data": {"dataset": "synthetic", "epipolar_labels": True}}}}
    assert data_config_for([meta], {}).epipolar_labels is False   # scored as every other model
    # a model trained with extra resolutions is scored on the native cameras, or --resize's
    meta["extra"]["configs"]["data"]["train_scales"] = "0.5,2"
    assert data_config_for([meta], {}).train_scales is None
    assert data_config_for([meta], {"resize": "320x240"}).resize == "320x240"
    # a model trained on a real room joined with a random-camera synthetic world is scored on
    # another real room without the synthetic world's settings
    meta = {"extra": {"configs": {"data": {"dataset": "tum,synthetic", "data_root": "tum_dir",
                                           "synthetic_random_camera": True, "synthetic_max_pairs": 80}}}}
    d = data_config_for([meta], {"dataset": "eth3d", "data_root": "holo_dir"})
    assert (d.synthetic_random_camera, d.synthetic_max_pairs, d.data_root) == (False, None, "holo_dir")
    assert data_config_for([meta], {}).synthetic_max_pairs == 80


def test_gt_from_homography(rng):
    H = np.array([[1.1, 0.02, -20], [0.01, 0.95, 15], [1e-5, 0, 1]])
    kp0 = rng.uniform([0, 0], [639, 479], (150, 2)).astype(np.float32)
    kp0 = kp0[F.nms(kp0, np.ones(len(kp0)), 10.0)]
    kp1 = cv2.perspectiveTransform(kp0[None].astype(np.float64), H)[0].astype(np.float32)
    gt = GT.gt_from_homography(kp0, kp1, H, (480, 640), (480, 640))
    inside = (kp1[:, 0] > -0.5) & (kp1[:, 0] < 639.5) & (kp1[:, 1] > -0.5) & (kp1[:, 1] < 479.5)
    np.testing.assert_array_equal(gt.matches0[inside], np.arange(len(kp0))[inside])
    assert np.all(gt.matches0[~inside] == GT.UNMATCHED)


def test_compact_gt_reproduces_projection_positives(tmp_path, rng):
    depth = np.full((480, 640), 2.0, np.float32)
    kp0 = rng.uniform([20, 20], [620, 460], (120, 2)).astype(np.float32)
    kp1 = np.concatenate([kp0[:80] + rng.normal(0, 3, (80, 2)).astype(np.float32),
                          rng.uniform([20, 20], [620, 460], (30, 2)).astype(np.float32)])
    gt = GT.gt_from_depth(kp0, kp1, depth, depth, K, K, np.eye(4))
    save_gt(tmp_path / "g.npz", gt)
    dense = projection_dist(load_gt(tmp_path / "g.npz"), 120, 110)
    m = np.ones((1, 120), bool), np.ones((1, 110), bool)
    for margin in (3.0, 10.0):
        a = np.asarray(projection_positives(gt.dist[None], *m, margin))
        b = np.asarray(projection_positives(dense[None], *m, margin))
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- features

def test_features_sift_orb_nms_and_fill(seq):
    img = seq.image(0)
    for ex, dim in (("sift", 128), ("orb", 256)):
        f = F.extract(img, F.FeatureConfig(extractor=ex, max_keypoints=300))
        assert f.kpts.shape == (300, 2) and f.desc.shape == (300, dim)
        np.testing.assert_allclose(np.linalg.norm(f.desc, axis=1), 1.0, atol=1e-5)
        d = np.linalg.norm(f.kpts[:, None] - f.kpts[None], axis=-1) + 1e9 * np.eye(300)
        assert d.min() >= 4.0 - 1e-4  # NMS radius
    # SIFT describes every detection in one pass and keeps N: the same descriptors as
    # OpenCV's compute() on the kept keypoints (which builds the pyramid again)
    f = F.extract(img, F.FeatureConfig(max_keypoints=300))
    sift = cv2.SIFT_create()
    kps = [k for k in sift.detect(img, None)]
    pts = np.array([k.pt for k in kps], np.float32)
    kept = [kps[i] for i in F.nms(pts, np.array([k.response for k in kps]), 4.0)[:300]]
    kept, ref = sift.compute(img, kept)
    np.testing.assert_array_equal(f.kpts, np.array([k.pt for k in kept], np.float32))
    np.testing.assert_allclose(f.desc, ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-6)
    blank = np.full((480, 640), 100, np.uint8)
    assert F.extract(blank, F.FeatureConfig(max_keypoints=64, nms_radius=0)).kpts.shape == (0, 2)
    f = F.extract(blank, F.FeatureConfig(max_keypoints=64, fill_random=True), np.random.default_rng(0))
    assert f.kpts.shape == (64, 2) and f.random.all() and np.all(f.scores == 0)
    f = F.extract(blank, F.FeatureConfig(max_keypoints=64))
    assert f.kpts.shape == (0, 2) and f.desc.shape == (0, 128)
    with pytest.raises(ValueError, match="FeatureConfig.extractor"):
        F.FeatureConfig(extractor="akaze")
    with pytest.raises(ValueError, match="image: expected uint8"):
        F.extract(blank.astype(np.float32))


def _sift_top_n_reference(img, n):
    """The detector's raw top-n as every detection described, then the stable top-n by response."""
    kps, desc = cv2.SIFT_create().detectAndCompute(img, None)
    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    keep = F.nms(pts, np.array([k.response for k in kps], np.float32), 0.0, n)
    return pts[keep], desc[keep] / np.linalg.norm(desc[keep], axis=1, keepdims=True)


@pytest.mark.parametrize("n", [16, 100, 300, 5000])
def test_raw_sift_top_n_lets_sift_keep_it_and_gives_the_same_rows(seq, n):
    """Without NMS, extract() has SIFT keep its top-N before describing (fewer descriptors): the
    same keypoints, descriptors and row order as describing every detection and keeping the
    stable top-N by response (ties at the boundary, SIFT's second orientations, included); more
    than it detects gives every detection."""
    for i in (0, 5):
        img = seq.image(i)
        ref_pts, ref_desc = _sift_top_n_reference(img, n)
        f = F.extract(img, F.FeatureConfig(max_keypoints=n, nms_radius=0))
        np.testing.assert_array_equal(f.kpts, ref_pts)
        np.testing.assert_allclose(f.desc, ref_desc, atol=1e-6)


def test_a_lower_sift_contrast_threshold_fills_blurred_frames_and_keeps_textured_ones(seq):
    """FeatureConfig.contrast_threshold: where the default finds at least N, a lower threshold
    gives the same top-N rows; where it finds fewer (a blurred frame), the lower one returns
    them all plus the next strongest, up to N."""
    raw = F.FeatureConfig(max_keypoints=100, nms_radius=0)
    low = dataclasses.replace(raw, contrast_threshold=0.01)
    img = seq.image(0)
    a, b = F.extract(img, raw), F.extract(img, low)
    assert len(a.kpts) == 100
    np.testing.assert_array_equal(a.kpts, b.kpts)
    np.testing.assert_array_equal(a.desc, b.desc)
    blurred = cv2.GaussianBlur(img, (0, 0), 4.0)
    full = dataclasses.replace(raw, max_keypoints=2000)
    a, b = F.extract(blurred, full), F.extract(blurred, dataclasses.replace(full, contrast_threshold=0.005))
    assert 0 < len(a.kpts) < len(b.kpts)
    assert {tuple(p) for p in a.kpts.tolist()} <= {tuple(p) for p in b.kpts.tolist()}
    # the cache name of the default settings is the one older versions gave them
    assert F.FeatureConfig().key() == F.FeatureConfig(contrast_threshold=0.04).key() == "47cd6a548d"
    assert low.key() != raw.key()
    for bad in (0, 1.0, -0.1, True, "0.02"):
        with pytest.raises(ValueError, match="FeatureConfig.contrast_threshold"):
            F.FeatureConfig(contrast_threshold=bad)
    with pytest.raises(ValueError, match="contrast_threshold: a SIFT setting"):
        F.FeatureConfig(extractor="orb", contrast_threshold=0.01)


def test_fill_contrast_threshold_detects_again_only_where_too_few_were_found(seq):
    """FeatureConfig.fill_contrast_threshold: a frame with max_keypoints at the usual threshold
    keeps exactly those features; one with fewer gets exactly the lower threshold's."""
    for nms_radius in (0.0, 4.0):
        usual = F.FeatureConfig(max_keypoints=100, nms_radius=nms_radius)
        fill = dataclasses.replace(usual, fill_contrast_threshold=0.005)
        low = dataclasses.replace(usual, contrast_threshold=0.005)
        sharp, blurred = seq.image(0), cv2.GaussianBlur(seq.image(0), (0, 0), 6.0)
        a, b = F.extract(sharp, usual), F.extract(sharp, fill)
        assert len(a.kpts) == 100
        np.testing.assert_array_equal(a.kpts, b.kpts)
        np.testing.assert_array_equal(a.desc, b.desc)
        many = [dataclasses.replace(x, max_keypoints=2000) for x in (usual, fill, low)]
        a, b, c = (F.extract(blurred, x) for x in many)
        assert len(a.kpts) < 2000 and len(b.kpts) > len(a.kpts), (len(a.kpts), len(b.kpts))
        np.testing.assert_array_equal(b.kpts, c.kpts)
        np.testing.assert_array_equal(b.desc, c.desc)
    assert fill.key() != usual.key() and F.FeatureConfig(fill_contrast_threshold=0.0).key() == "47cd6a548d"
    for bad in (0.04, 0.05, -0.01, True):
        with pytest.raises(ValueError, match="FeatureConfig.fill_contrast_threshold"):
            F.FeatureConfig(fill_contrast_threshold=bad)
    with pytest.raises(ValueError, match="fill_contrast_threshold: a SIFT setting"):
        F.FeatureConfig(extractor="orb", fill_contrast_threshold=0.01)


# ----------------------------------------------------------------------------- pairs

def test_overlap_score(seq):
    d = seq.depth(0)
    assert overlap_score(d, d, seq.K, seq.K, np.eye(4)) > 0.99
    T_away = np.eye(4)
    T_away[:3, :3] = np.asarray(g.so3_exp(np.array([0.0, np.pi, 0.0])))  # looking backwards
    assert overlap_score(d, d, seq.K, seq.K, T_away) == 0.0
    o = overlap_score(seq.depth(0), seq.depth(20), seq.K, seq.K, motion.gt_relative_pose(seq, 0, 20))
    assert 0.0 < o < 1.0


def test_mine_pairs_and_batches(seq, tmp_path):
    cfg = PairConfig(max_pairs=12)
    feat = F.FeatureConfig(max_keypoints=256, fill_random=True)
    ds = PairDataset([seq], "synthetic", feat, cfg, tmp_path)
    assert len(ds) == 12
    for r in ds.records:
        assert 1 <= r.j - r.i <= cfg.max_gap and r.overlap >= 0.3 and r.num_matches >= 50
        assert r.err_m <= 0.1 and r.err_deg <= 8
    again = PairDataset([seq], "synthetic", feat, cfg, tmp_path)  # from the cache
    assert [(r.i, r.j) for r in again.records] == [(r.i, r.j) for r in ds.records]
    batches = list(ds.batches(4, 256, seed=1))
    assert len(batches) == 3
    b = batches[0]
    assert b.pairs.kpts0.shape == (4, 256, 2) and b.pairs.prior.d2_AB.shape == (4, 256, 256)
    assert b.gt_matches0.shape == (4, 256) and (b.gt_matches0 >= 0).sum() >= 4 * 50
    # the prior from the (noise-free) IMU puts GT matches at ~0 distance
    i = np.nonzero(b.gt_matches0[0] >= 0)[0]
    d_px = np.sqrt(b.pairs.prior.d2_AB[0, i, b.gt_matches0[0, i]]) * 640
    assert np.median(d_px) < 2.0


def test_split_sequences():
    s = split_sequences([f"s{k}" for k in range(8)])
    assert s == {"train": [f"s{k}" for k in range(6)], "val": ["s6"], "test": ["s7"]}
    assert split_sequences(["a"]) == {"train": ["a"], "val": [], "test": []}


def test_prior_noise_draws(seq, tmp_path):
    """Training priors: GT + an error within the bounds, a new one per draw, reproducible."""
    cfg = PairConfig(max_pairs=4)
    feat = F.FeatureConfig(max_keypoints=128, fill_random=True)
    ds = PairDataset([seq], "synthetic", feat, cfg, tmp_path, prior_noise=(2.0, 0.04))
    errs = []
    for k in range(len(ds)):
        r = ds.records[k]
        np.testing.assert_array_equal(ds.prior_pose(k, None), r.T_prior)  # no draw: the pair's own prior
        T0, T0b, T1 = ds.prior_pose(k, 0), ds.prior_pose(k, 0), ds.prior_pose(k, 1)
        np.testing.assert_array_equal(T0, T0b)
        assert not np.allclose(T0, T1)
        for T in (T0, T1):
            e_R, e_t = (float(x) for x in g.pose_error(T, r.T_gt))
            assert e_R <= 2.0 + 1e-3 and e_t <= 0.04 + 1e-6
            errs.append(e_R)
    assert max(errs) > 0.2  # really perturbed
    # the prior of a noisy draw moves GT matches away from distance 0
    _, pr_clean, m0, _, _ = ds.example(0, 128)
    _, pr_noisy, _, _, _ = ds.example(0, 128, draw=3)
    i = np.nonzero(m0 >= 0)[0]
    d_clean = np.median(pr_clean.d2_AB[i, m0[i]])
    d_noisy = np.median(pr_noisy.d2_AB[i, m0[i]])
    assert d_noisy > d_clean


def test_prior_dropout_draws(seq, tmp_path):
    """A share of the training examples comes without a prior: a new choice per draw,
    reproducible, never without a draw, and the pose errors stay as they were."""
    cfg = PairConfig(max_pairs=4)
    feat = F.FeatureConfig(max_keypoints=128, fill_random=True)
    plain = PairDataset([seq], "synthetic", feat, cfg, tmp_path, prior_noise=(2.0, 0.04))
    ds = PairDataset([seq], "synthetic", feat, cfg, tmp_path, prior_noise=(2.0, 0.04), prior_dropout=0.3)
    with pytest.raises(ValueError, match="prior_dropout"):
        PairDataset([seq], "synthetic", feat, cfg, tmp_path, prior_dropout=1.0)
    drawn = np.array([[ds.drops_prior(k, d) for k in range(50)] for d in range(40)])
    assert 0.25 < drawn.mean() < 0.35
    assert (drawn != drawn[:1]).any()  # another choice in another draw
    assert [ds.drops_prior(k, 5) for k in range(50)] == list(drawn[5])
    assert not any(ds.drops_prior(k, None) for k in range(50))
    assert not any(plain.drops_prior(k, d) for k in range(5) for d in range(5))
    d_drop = next(d for d in range(40) if drawn[d, 0])
    d_keep = next(d for d in range(40) if not drawn[d, 0])
    np.testing.assert_array_equal(ds.prior_pose(0, d_keep), plain.prior_pose(0, d_keep))
    pr = ds.example(0, 128, draw=d_drop).prior
    assert not pr.valid_A.any() and not pr.valid_B.any() and not np.asarray(pr.d2_AB).any()
    kept, ref = ds.example(0, 128, draw=d_keep).prior, plain.example(0, 128, draw=d_keep).prior
    np.testing.assert_array_equal(kept.valid_A, ref.valid_A)
    np.testing.assert_array_equal(kept.pred_AB, ref.pred_AB)
    assert kept.valid_A.any()
    assert ds.example(0, 128).prior.valid_A.any()  # no draw (test split): the pair's own prior


def test_frame_splits_are_disjoint_with_guard_bands():
    sp = frame_splits(694, (450, 540), guard=30, val_guard=10)
    assert sp["test"] == ((450, 540),)
    frames = {k: {i for a, b in v for i in range(a, b)} for k, v in sp.items()}
    assert not (frames["train"] & frames["test"]) and not (frames["val"] & frames["test"])
    assert not (frames["train"] & frames["val"])
    dist = lambda x, y: min(abs(i - j) for i in x for j in y)  # noqa: E731
    assert dist(frames["train"], frames["test"]) > 30 and dist(frames["val"], frames["test"]) > 30
    assert dist(frames["train"], frames["val"]) > 10
    assert len(frames["train"]) > 400 and len(frames["val"]) > 30
    last = frame_splits(373)  # default: the last 20 % are the test frames
    assert last["test"] == ((298, 373),) and last["train"][0][0] == 0
    with pytest.raises(ValueError, match="outside"):
        frame_splits(100, (200, 300))


def test_mining_respects_frame_ranges(seq, tmp_path):
    cfg = PairConfig(max_pairs=50, frames=((0, 12),))
    ds = PairDataset([seq], "synthetic", F.FeatureConfig(max_keypoints=128, fill_random=True), cfg, tmp_path)
    assert len(ds) > 0 and all(r.j < 12 for r in ds.records)
    with pytest.raises(ValueError, match="PairConfig.frames"):
        PairConfig(frames=((5, 5),))


@pytest.mark.slow  # ~25 s (renders with every camera effect); python -m pytest -m slow
def test_camera_effects(tmp_path):
    """Default synthetic frames carry exposure changes, noise and JPEG; they stay deterministic."""
    cfg = S.SyntheticConfig(sequences=1, duration_s=0.2, seed=5)
    root = S.generate(tmp_path / "a", cfg)[0]
    s = read_eth3d(root)[0]
    assert all(f.image.suffix == ".jpg" for f in s.frames)
    ideal = S.generate(tmp_path / "b", S.SyntheticConfig(sequences=1, duration_s=0.2, seed=5, photometric=None))[0]
    a, b = s.image(0).astype(float), read_eth3d(ideal)[0].image(0).astype(float)
    assert np.abs(a - b).mean() > 3  # gamma, gain, vignetting, noise
    # sensor noise on a flat grey frame: the pixel-to-pixel std is the model's sqrt(read^2 + shot I)
    ph = S.Photometric(vignetting=0.0, light_gradient=0.0, defocus_px=0.0, exposure_std=0.0, gamma=(1.0, 1.0))
    flat = np.full((120, 160, 3), 128, np.uint8)
    rng = np.random.default_rng(0)
    out = S.apply_camera(flat, 0.0, np.zeros(3), s.K, ph, S.draw_exposure(rng, ph), rng).astype(float)
    expected = np.sqrt(ph.read_noise ** 2 + ph.shot_noise * 128)
    assert abs(out.std() - expected) < 0.15 * expected and abs(out.mean() - 128) < 1
    # motion blur: a camera turning at 2 rad/s smears a vertical edge over ~f * 2 * 12 ms = 13 px
    edge = np.zeros((60, 80, 3), np.uint8)
    edge[:, 40:] = 200
    quiet = ph._replace(read_noise=0.0, shot_noise=0.0)
    sharp = S.apply_camera(edge, 0.0, np.zeros(3), s.K, quiet, S.draw_exposure(rng, quiet), rng)[30, :, 0]
    moved = S.apply_camera(edge, 0.0, np.array([0.0, 2.0, 0.0]), s.K, quiet, S.draw_exposure(rng, quiet), rng)[30, :, 0]
    ramp = lambda row: int(np.sum((row > 20) & (row < 180)))  # noqa: E731
    assert ramp(sharp) <= 1 and 8 <= ramp(moved) <= 16
    again = S.generate(tmp_path / "c", cfg)[0]
    name = s.frames[3].image.name
    assert (root / "rgb" / name).read_bytes() == (again / "rgb" / name).read_bytes()


SHARED_CACHE_WRITER = """
import json, sys, time
from pathlib import Path
from jaxglue import features as F
from jaxglue.data import read_eth3d
from jaxglue.data import synthetic as S
from jaxglue.data.pairs import PairConfig, PairDataset

out, go = Path(sys.argv[1]), Path(sys.argv[2])
cfg = S.SyntheticConfig(sequences=1, duration_s=0.2, imu_noise=None, photometric=None, seed=11)
while not go.exists():  # both writers start together
    time.sleep(0.01)
root = S.generate(out / "synthetic", cfg)[0]
ds = PairDataset(read_eth3d(root), "synthetic", F.FeatureConfig(max_keypoints=64, fill_random=True),
                 PairConfig(max_pairs=3, max_gap=2, min_matches=5), out / "pairs")
print(json.dumps([[r.i, r.j, r.num_matches] for r in ds.records]))
"""


@pytest.mark.slow  # ~30 s (two rendering processes); python -m pytest -m slow
def test_two_processes_sharing_a_cache_render_and_mine_the_same_data(tmp_path):
    """Two processes that render the same synthetic sequence and mine the same pairs into one
    cache at the same moment both succeed, agree, and leave no temporaries behind."""
    import subprocess
    import sys

    script = tmp_path / "writer.py"
    script.write_text(SHARED_CACHE_WRITER)
    cache, go = tmp_path / "cache", tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, str(script), str(cache), str(go)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    go.touch()
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    records = [json.loads(o.strip().splitlines()[-1]) for o, _ in outs]
    assert records[0] == records[1] and len(records[0]) > 0
    name = S.sequence_name(S.SyntheticConfig(sequences=1, duration_s=0.2, imu_noise=None, photometric=None, seed=11), 0)
    assert [p.name for p in (cache / "synthetic").iterdir()] == [name]
    hidden = [p for p in cache.rglob(".*")]
    assert hidden == [], hidden
    seq = read_eth3d(cache / "synthetic" / name)[0]  # complete and readable
    assert len(seq) == 6 and all(f.image.is_file() for f in seq.frames)


@pytest.mark.parametrize("epipolar", [False, True])
def test_gt_padding_to_buckets_changes_no_label_and_compiles_once_per_bucket(seq, epipolar):
    """gt_from_depth pads keypoints to buckets (raw detector output differs in count per image):
    the labels equal the unpadded computation, and counts within a bucket share one program."""
    fa, fb = (F.extract(seq.image(k), F.FeatureConfig(nms_radius=0.0)) for k in (0, 6))
    da, db = seq.depth(0), seq.depth(6)
    # holes in the depth so that the epipolar labels (rays of depthless keypoints) take part
    da[:120, :200] = 0.0
    T = g.relative_pose_from_world(seq.frames[0].pose, seq.frames[6].pose)
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    for n0, n1 in ((300, 290), (301, 257)):      # both in the 512 bucket
        ka, kb = fa.kpts[:n0], fb.kpts[:n1]
        got = GT.gt_from_depth(ka, kb, da, db, seq.K, seq.K, T, epipolar=epipolar)
        ref = GT._gt_depth(f(ka), f(kb), f(da), f(db), f(seq.K), f(seq.K), f(T), 3.0, 5.0, 0.05, "nearest",
                           epipolar, 0.3, 100.0, True)      # unpadded, no masks
        np.testing.assert_array_equal(got.matches0, np.asarray(ref[0]))
        np.testing.assert_array_equal(got.matches1, np.asarray(ref[1]))
        np.testing.assert_array_equal(got.dist, np.asarray(ref[2]))
        assert (got.matches0 >= 0).sum() > 30
    before = GT._gt_depth._cache_size()
    for n0, n1 in ((280, 270), (310, 299), (333, 300)):
        GT.gt_from_depth(fa.kpts[:n0], fb.kpts[:n1], da, db, seq.K, seq.K, T, epipolar=epipolar)
    assert GT._gt_depth._cache_size() == before


def test_covariance_prior_draws_batch_with_metric_rows(seq, tmp_path):
    """--prior-covariance: every training example carries metric rows (dropped priors too),
    so batches stack; a draw's stated covariance is what the rows encode; no draw = point prior."""
    from jaxglue import uncertainty
    from jaxglue.data.pairs import iterate_batches as iter_batches
    cfg = PairConfig(max_pairs=4)
    feat = F.FeatureConfig(max_keypoints=128, fill_random=True)
    err = motion.PriorError(4.0, 0.08, "loguniform", 0.05, covariance=True, misstated=0.0)
    ds = PairDataset([seq], "synthetic", feat, cfg, tmp_path, prior_noise=err, prior_dropout=0.5)
    b = next(iter_batches(ds.example, len(ds), 4, 128, draw=2))     # as training draws them
    assert b.pairs.prior.metric_AB.shape == (4, 128, 2, 2)
    T, cov = ds.prior_draw(0, 2)
    assert cov.shape == (6, 6)
    _, pr, _, _, _ = ds.example(0, 128, draw=2)
    if pr.valid_A.any():   # (a dropped draw has no informative row)
        r = ds.records[0]
        (fa, za), _ = ds.features.get(ds.seqs[r.seq], r.i), ds.features.get(ds.seqs[r.seq], r.j)
        ref = uncertainty.covariance_metric(uncertainty.predicted_covariance(
            fa.kpts, za, seq.K.astype(np.float32), seq.K.astype(np.float32), T.astype(np.float32), cov),
            seq.image_size)
        n = len(fa.kpts)
        ok = np.asarray(pr.valid_A[:n])
        np.testing.assert_allclose(pr.metric_AB[:n][ok], np.asarray(ref)[ok], rtol=1e-4, atol=1e-6)
    assert ds.prior_draw(0, None)[1] is None and ds.example(0, 128)[1].metric_AB is None
    with pytest.raises(ValueError, match="prior_covariance"):
        DataConfig(prior_covariance=True)
    with pytest.raises(ValueError, match="prior_noise_min_deg"):
        DataConfig(prior_error="loguniform", prior_noise_min_deg=0.0)
    assert DataConfig(prior_error="loguniform", prior_covariance=True).prior_noise.covariance


@pytest.mark.parametrize("size", [(1280, 720), (320, 240), (500, 480)])
def test_resized_sequence_keeps_rays_depth_and_the_gt_warp(seq, size):
    """A resized camera (scale to cover, centre crop): every output pixel's ray under K' is the
    ray of its source position under K, its depth is the source's nearest depth, the image is
    the source resampled there, and a GT correspondence maps with the same formula."""
    from jaxglue.data.common import ResizedSequence, parse_size, resized

    r = resized(seq, *size)
    W2, H2 = size
    assert isinstance(r, ResizedSequence) and r.image_size == (H2, W2) and r.name == f"{seq.name}@{W2}x{H2}"
    img, d = r.image(3), r.depth(3)
    assert img.shape == (H2, W2) and d.shape == (H2, W2) and img.dtype == np.uint8
    (sx, sy), (x0, y0) = r.scale, r.offset
    assert abs(sx - sy) < 0.01                                   # square pixels kept
    uv = np.stack(np.meshgrid(np.arange(0, W2, 37.0), np.arange(0, H2, 29.0)), -1).reshape(-1, 2)
    src = np.stack([(uv[:, 0] + x0 + 0.5) / sx - 0.5, (uv[:, 1] + y0 + 0.5) / sy - 0.5], 1)
    ray = lambda K, p: np.c_[(p[:, 0] - K[0, 2]) / K[0, 0], (p[:, 1] - K[1, 2]) / K[1, 1]]
    np.testing.assert_allclose(ray(r.K, uv), ray(seq.K, src), atol=1e-9)
    d0 = seq.depth(3)
    n = np.clip(np.rint(src), 0, [seq.image_size[1] - 1, seq.image_size[0] - 1]).astype(int)
    inside = np.all(np.abs(src - n) <= 0.5 + 1e-6, 1)
    np.testing.assert_array_equal(d[uv[inside, 1].astype(int), uv[inside, 0].astype(int)], d0[n[inside, 1], n[inside, 0]])
    if sx > 1:   # bilinear upsampling: the source image sampled at the source position
        ref = cv2.remap(seq.image(3).astype(np.float32), src[:, 0].astype(np.float32)[None],
                        src[:, 1].astype(np.float32)[None], cv2.INTER_LINEAR)[0]
        assert np.abs(img[uv[:, 1].astype(int), uv[:, 0].astype(int)] - ref).mean() < 2.0
    # a GT warp A -> B in native pixels maps to the resized ones by u' = s (u + 1/2) - 1/2 - offset
    T = np.linalg.inv(seq.frames[5].pose) @ seq.frames[3].pose
    z = d0[n[:, 1], n[:, 0]].astype(np.float64)
    warp = lambda K, p: (lambda X: (X[:, :2] / X[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2])(
        (np.c_[ray(K, p), np.ones(len(p))] * z[:, None]) @ T[:3, :3].T + T[:3, 3])
    uB, uB2 = warp(seq.K, src), warp(r.K, uv)
    np.testing.assert_allclose(uB2, np.c_[sx * (uB[:, 0] + 0.5) - 0.5 - x0, sy * (uB[:, 1] + 0.5) - 0.5 - y0], atol=1e-6)
    with pytest.raises(ValueError, match="already resized"):
        resized(r, 320, 240)
    with pytest.raises(ValueError, match="--resize"):
        parse_size("1280")
    with pytest.raises(ValueError, match="resize"):
        DataConfig(resize="12x9")
    from jaxglue.data.common import scaled
    assert scaled(seq, 0.5).image_size == (240, 320)
    with pytest.raises(ValueError, match=r"scale factor 0.02: .*would become 13x10, under 16 pixels"):
        scaled(seq, 0.02)


@pytest.mark.slow  # ~23 s (SIFT and labels at two resolutions); python -m pytest -m slow
def test_a_resized_camera_scores_the_native_pairs_relabelled_at_its_resolution(seq, tmp_path):
    """--resize / --train-scales: a resized camera takes the source's pairs (same frames, prior
    and GT pose) instead of mining its own, so a pixel threshold cannot change which pairs a
    resolution is scored on; its labels are its own keypoints under that pose, a pair under
    min_matches there is kept, and a pair list of the old per-resolution rule is not read."""
    from jaxglue.data.common import resized
    from jaxglue.data.pairs import _gt_path

    cfg = PairConfig(max_pairs=4)
    feat = F.FeatureConfig(max_keypoints=128, fill_random=False, nms_radius=0.0)
    small = resized(seq, 40, 30)     # a camera with few keypoints: fewer GT matches than min_matches
    stale = _gt_path(tmp_path, "synthetic", feat, cfg, small.name)   # the old rule's folder: its list and labels
    stale.mkdir(parents=True)
    (stale / "pairs.json").write_text(json.dumps({"pairs": [], "failures": []}))
    native = PairDataset([seq], "synthetic", feat, cfg, tmp_path)
    for cam in (resized(seq, 960, 720), small):
        ds = PairDataset([cam], "synthetic", feat, cfg, tmp_path)
        assert [(r.i, r.j) for r in ds.records] == [(r.i, r.j) for r in native.records] and len(ds) == 4
        for r, n in zip(ds.records, native.records):
            assert r.seq == cam.name
            np.testing.assert_array_equal(r.T_gt, n.T_gt)
            np.testing.assert_array_equal(r.T_prior, n.T_prior)
        r = ds.records[0]
        (fa, _), (fb, _) = ds.features.get(cam, r.i), ds.features.get(cam, r.j)
        ref = GT.gt_from_depth(fa.kpts, fb.kpts, cam.depth(r.i), cam.depth(r.j), cam.K, cam.K, r.T_gt,
                               cfg.pos_th, cfg.neg_th, cfg.max_rel_depth_error)
        np.testing.assert_array_equal(ds.eval_pair(0).gt_matches0, ref.matches0)
        assert r.num_matches == ref.num_matches
    assert min(r.num_matches for r in ds.records) < cfg.min_matches   # the small crop's pairs stay
    again = PairDataset([small], "synthetic", feat, cfg, tmp_path)  # from its own cache file
    assert [(r.i, r.j, r.num_matches) for r in again.records] == [(r.i, r.j, r.num_matches) for r in ds.records]
    assert sorted(p.name for p in stale.iterdir()) == ["native-pairs", "pairs.json"]   # no old-rule file touched


def test_train_scales_add_scaled_cameras_to_the_training_split_only(syn_dir, tmp_path):
    """--train-scales: each factor adds the sequence as a camera with that many times the pixels
    per side (K scaled with it) to the training split, with its own features and labels, while
    validation and test keep the native camera alone."""
    from jaxglue.data.common import parse_scales
    from jaxglue.data.splits import DataConfig, build_splits

    kw = dict(dataset="eth3d", data_root=str(syn_dir), cache_dir=str(tmp_path), keypoints=256, max_pairs=6, guard_frames=0, test_frames="eth3d=26:30",
              nms_radius=0.0, fill_random=False)
    plain = build_splits(DataConfig(**kw), log=lambda *_: None)
    multi = build_splits(DataConfig(**kw, train_scales="0.5,2"), log=lambda *_: None)
    cams = [next(iter(p.seqs.values())) for p in multi["train"].parts]
    assert [c.image_size for c in cams] == [(480, 640), (240, 320), (960, 1280)]
    assert cams[1].name.endswith("@320x240") and cams[2].name.endswith("@1280x960")
    np.testing.assert_allclose(cams[2].K[0, 0], 2 * cams[0].K[0, 0])
    assert len(multi["train"]) == 3 * len(plain["train"]) > 0   # each scaled camera takes the native pairs
    for split in ("val", "test"):
        assert len(multi[split]) == len(plain[split])
        assert all(s.image_size == (480, 640) for p in multi[split].parts for s in p.seqs.values())
    # each scaled camera's examples carry its own image size and keypoints inside it
    big = multi["train"].parts[2]
    b = big.example(0, 256)[0]
    assert tuple(np.asarray(b.size0)) == (960, 1280)
    assert parse_scales("0.5, 2") == (0.5, 2.0)
    for bad in ("1", "0.1", "2,2", "x", ""):
        with pytest.raises(ValueError, match="train-scales"):
            DataConfig(train_scales=bad)
    with pytest.raises(ValueError, match="resize"):
        DataConfig(train_scales="2", resize="320x240")


def test_nms_is_greedy_suppression_strongest_first(rng):
    """features.nms against a brute-force greedy reference: strongest first (stable order for
    equal responses), a point survives when no kept point lies strictly within the radius;
    integer coordinates put points exactly on cell borders and at exactly the radius."""
    def reference(pts, response, radius):
        keep = []
        for i in np.argsort(-response, kind="stable"):
            if all(np.sum((pts[k] - pts[i]) ** 2) >= radius * radius for k in keep):
                keep.append(i)
        return np.array(keep, np.int64)

    for n in (1, 60, 500):
        for radius in (2.0, 4.0, 13.0):
            pts = rng.uniform(0, 200, (n, 2)).astype(np.float32)
            pts[: n // 3] = np.round(pts[: n // 3] / 2) * 2
            response = rng.integers(0, 20, n).astype(np.float32)
            full = F.nms(pts, response, radius)
            np.testing.assert_array_equal(full, reference(pts, response, radius))
            for limit in (1, 7, n + 5):  # stopping early keeps the same first ones
                np.testing.assert_array_equal(F.nms(pts, response, radius, limit), full[:limit])
    pts = rng.uniform(0, 50, (40, 2)).astype(np.float32)
    np.testing.assert_array_equal(F.nms(pts, np.arange(40.0), 0.0), np.arange(40)[::-1])
    assert F.nms(np.zeros((0, 2), np.float32), np.zeros(0), 4.0).shape == (0,)


def test_drawn_cameras_cover_the_sizes_and_fields_of_view():
    """draw_camera: every listed size, horizontal FOV in [50, 95] deg, near-square pixels and a
    principal point within 3 % of the centre."""
    rng = np.random.default_rng(0)
    cams = [S.draw_camera(rng) for _ in range(400)]
    assert {(w, h) for _, w, h in cams} == set(S.CAMERA_SIZES)
    for K, w, h in cams:
        hfov = np.rad2deg(2 * np.arctan(w / 2 / K[0, 0]))
        assert 50 <= hfov <= 95 and abs(K[1, 1] / K[0, 0] - 1) <= 0.02 + 1e-9
        assert abs(K[0, 2] - (w - 1) / 2) <= 0.03 * w and abs(K[1, 2] - (h - 1) / 2) <= 0.03 * h


def test_a_random_camera_sees_the_fixed_cameras_scene_and_motion_under_its_own_name(tmp_path):
    """random_camera changes only the camera: the same GT trajectory and IMU as the fixed camera's
    sequence, images of the drawn size whose depth agrees with K and the GT motion, and a folder
    name of its own (caches are keyed by it)."""
    base = S.SyntheticConfig(sequences=1, duration_s=0.1, imu_noise=None, photometric=None, seed=2)
    rand = dataclasses.replace(base, random_camera=True)
    fixed_root = S.generate(tmp_path / "a", base)[0]
    root = S.generate(tmp_path / "b", rand)[0]
    assert root.name == S.sequence_name(rand, 0) != fixed_root.name == S.sequence_name(base, 0)
    assert S.sequence_name(S.SyntheticConfig(), 3) == "synthetic_000_003"  # the default world's names stay
    K, w, h = S.draw_camera(np.random.default_rng([2, 0, 1]))
    s, f = read_eth3d(root)[0], read_eth3d(fixed_root)[0]
    np.testing.assert_allclose(s.K, K, rtol=1e-6)
    assert s.image(0).shape[:2] == (h, w) and s.depth(0).shape == (h, w)
    np.testing.assert_array_equal(s.gt_poses, f.gt_poses)
    np.testing.assert_array_equal(s.imu.gyro, f.imu.gyro)
    meta = json.loads((root / S.META_FILE).read_text())
    assert meta["camera"]["width"] == w and np.allclose(meta["camera"]["K"], K)
    # frame 0 warped into frame 2 with its depth and the GT motion lands on the same intensities
    T = motion.gt_relative_pose(s, 0, 2)
    good, wrong = warp_photo_error(s, 0, 2, T, margin=8), warp_photo_error(s, 0, 2, np.linalg.inv(T), margin=8)
    assert good < 3.0 and good < 0.3 * wrong, (good, wrong)


@pytest.mark.slow  # ~40 s (three random-camera sequences rendered and mined); python -m pytest -m slow
def test_train_scales_leave_the_random_camera_world_native(tmp_path):
    """With --synthetic-random-camera the synthetic world's cameras already vary, so
    --train-scales adds scaled copies of the real sequences only (none of a synthetic one)."""
    from jaxglue.data.splits import DataConfig, build_splits

    dcfg = DataConfig(dataset="synthetic", cache_dir=str(tmp_path), keypoints=128, synthetic_sequences=3,
                      synthetic_duration_s=0.3, max_pairs=4, train_scales="0.5,2", synthetic_random_camera=True,
                      nms_radius=0.0, fill_random=False)
    train = build_splits(dcfg, log=lambda *_: None, which=("train",))["train"]
    names = [s.name for p in train.parts for s in p.seqs.values()]
    assert names and not any("@" in n for n in names)
    sizes = {S.draw_camera(np.random.default_rng([0, i, 1]))[1:] for i in range(3)}
    assert {tuple(s.image_size[::-1]) for p in train.parts for s in p.seqs.values()} <= sizes


def test_config_for_gives_each_shipped_model_the_keypoints_it_was_trained_on(tmp_path):
    import jaxglue

    pre = F.config_for("pretrained")
    assert (pre.extractor, pre.nms_radius, pre.max_keypoints, pre.fill_random) == ("sift", 0.0, 512, False)
    assert pre.key() == F.FeatureConfig(nms_radius=0.0).key()        # the training cache of the raw top-N
    # an older record without the NMS field: trained with the 4-px NMS of its time
    assert F.config_for("sift-prior-l2").nms_radius == 4.0
    assert F.config_for("orb-prior-l2").extractor == "orb"
    assert F.config_for("pretrained", max_keypoints=2048).max_keypoints == 2048
    cfg = jaxglue.MatcherConfig(descriptor_dim=32, model_dim=32, layers=1, keypoint_encoder_layers=(16,))
    bare = jaxglue.save(jaxglue.init(cfg, 0), tmp_path / "bare")     # no training record
    with pytest.raises(ValueError, match="no training record"):
        F.config_for(bare)
