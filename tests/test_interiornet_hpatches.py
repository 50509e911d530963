"""InteriorNet (written here in its on-disk format from the synthetic renderer) and HPatches."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jaxglue import geometry as g
from jaxglue.data import DataError, HomographyDataset, read_hpatches, read_interiornet, random_pairs_from_folder
from jaxglue.data import synthetic as S
from jaxglue.data.homography import perturb_homography, random_homography
from jaxglue.geometry import corner_error
from jaxglue.data.interiornet import GL_TO_CV, K_INTERIORNET
from jaxglue.features import FeatureConfig


def write_interiornet(root, rng, n=3):
    """Frames rendered by jaxglue's ray caster, stored as InteriorNet stores them."""
    scene = S.make_scene(rng)
    traj = S.make_trajectory(rng, scene)
    (root / "cam0" / "data").mkdir(parents=True)
    (root / "depth0" / "data").mkdir(parents=True)
    gt_dir = root / "velocity_angular_1_1"
    (gt_dir / "imu0").mkdir(parents=True)
    poses, rows_rgb, rows_gt = [], [], []
    vv, uu = np.mgrid[0:480, 0:640].astype(np.float64)
    x, y = (uu - 320) / 600, (vv - 240) / 600
    for k in range(n):
        t_ns = 31666668 + 40000000 * k
        t = 0.1 * k
        pose = np.eye(4)
        pose[:3, :3] = np.asarray(traj.rotation(t))
        pose[:3, 3] = np.asarray(traj.position(t))
        img, z = S.render(scene, pose, K_INTERIORNET, (480, 640))
        ray_mm = np.round(z * np.sqrt(1 + x * x + y * y) * 1000).astype(np.uint16)
        name = f"{t_ns:019d}.png"
        cv2.imwrite(str(root / "cam0" / "data" / name), img)
        cv2.imwrite(str(root / "depth0" / "data" / name), np.dstack([ray_mm] * 3))  # 3 equal channels
        rows_rgb.append(f"{t_ns:019d},{name}")
        R_gl = pose[:3, :3] @ GL_TO_CV
        q = np.asarray(g.rotmat_to_quat(R_gl.astype(np.float32), "wxyz"))
        rows_gt.append(f"{t_ns}, {pose[0, 3]:.9f}, {pose[1, 3]:.9f}, {pose[2, 3]:.9f}, " + ", ".join(f"{v:.9f}" for v in q))
        poses.append(pose)
    head = "#timestamp [ns],filename\n"
    (root / "cam0" / "data.csv").write_text(head + "\n".join(rows_rgb) + "\n")
    (root / "depth0" / "data.csv").write_text(head + "\n".join(rows_rgb) + "\n")
    (gt_dir / "cam0_gt.visim").write_text("#timestamp, px, py, pz, qw, qx, qy, qz\n" + "\n".join(rows_gt) + "\n")
    imu = [f"{31666668 + 5000000 * k},0.1,0.2,0.3,0.0,0.0,9.81" for k in range(20)]
    (gt_dir / "imu0" / "data.csv").write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n" + "\n".join(imu) + "\n")
    return poses


def test_interiornet_reader_converts_frames_and_depth(tmp_path, rng):
    root = tmp_path / "3FO4K5G1L00B" / "original_1_1"
    poses = write_interiornet(root, rng)
    seqs = read_interiornet(tmp_path)
    assert len(seqs) == 1
    s = seqs[0]
    assert len(s) == 3 and s.depth_kind == "ray" and s.imu is not None and s.imu.t.shape == (20,)
    np.testing.assert_allclose(s.frames[0].timestamp, 0.031666668)
    for k in range(3):
        np.testing.assert_allclose(s.frames[k].pose, poses[k], atol=1e-5)  # OpenGL -> OpenCV undone
    # depth: ray length in mm -> z in metres; the reprojection of frame 0 into frame 2 agrees
    z0, z2 = s.depth(0), s.depth(2)
    assert z0.dtype == np.float32 and z0.min() > 0
    T = np.linalg.inv(s.frames[2].pose) @ s.frames[0].pose
    vv, uu = np.mgrid[20:460:8, 20:620:8]
    kp = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32)
    w, ok = g.warp_points(kp, z0, s.K, s.K, T, depth_mode="nearest")
    w, ok = np.asarray(w), np.asarray(ok)
    ins = ok & (w[:, 0] > 1) & (w[:, 0] < 638) & (w[:, 1] > 1) & (w[:, 1] < 478)
    zi = np.asarray(g.sample_depth(z2, w[ins], "nearest")[0])
    Xb = g.se3_apply(T, g.backproject(s.K, kp[ins], np.asarray(g.sample_depth(z0, kp[ins], "nearest")[0])))
    rel = np.abs(np.asarray(Xb)[:, 2] - zi) / zi
    assert np.median(rel) < 0.01


def test_interiornet_errors(tmp_path):
    (tmp_path / "seq" / "cam0").mkdir(parents=True)
    (tmp_path / "seq" / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n1,a.png\n")
    with pytest.raises(DataError, match="missing depth0/data.csv"):
        read_interiornet(tmp_path / "seq")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no InteriorNet sequences"):
        read_interiornet(tmp_path / "empty")


def test_hpatches_real_sample(shared_data, tmp_path):
    root = shared_data / "hpatches_v_churchill"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    pairs = read_hpatches(root)
    assert [p.name for p in pairs] == [f"churchill/1-{k}" for k in range(2, 7)]
    ds = HomographyDataset(pairs, "hpatches", FeatureConfig(max_keypoints=256, fill_random=True), tmp_path,
                           corner_noise_px=5.0)
    (fields, prior, m0, m1, dist) = ds.example(0, 256)
    assert fields[8].tolist() == [1024.0, 768.0]  # (H, W) of the portrait images
    assert (m0 >= 0).sum() > 80  # SOURCE.md: SIFT inliers agree with H to < 3 px
    i = np.nonzero(m0 >= 0)[0]
    err_px = np.sqrt(prior.d2_AB[i, m0[i]]) * 768
    assert np.median(err_px) < 20  # 5 px corner noise


def test_hpatches_format_and_errors(tmp_path):
    seq = tmp_path / "v_test"
    seq.mkdir()
    img = np.random.default_rng(0).integers(0, 255, (60, 80, 3)).astype(np.uint8)
    cv2.imwrite(str(seq / "1.ppm"), img)
    cv2.imwrite(str(seq / "2.ppm"), img)
    (seq / "H_1_2").write_text("1 0 3\n0 1 -2\n0 0 1\n")
    pairs = read_hpatches(tmp_path)
    np.testing.assert_allclose(pairs[0].H, [[1, 0, 3], [0, 1, -2], [0, 0, 1]])
    (seq / "H_1_2").write_text("1 0 3\n0 1 -2\n")
    with pytest.raises(DataError, match="H_1_2: expected 3 rows"):
        read_hpatches(tmp_path)
    (seq / "H_1_3").write_text("1 0 0\n0 1 0\n0 0 1\n")
    (seq / "H_1_2").write_text("1 0 3\n0 1 -2\n0 0 1\n")
    with pytest.raises(DataError, match="H_1_3 has no image 3.ppm"):
        read_hpatches(tmp_path)


def test_random_homographies_and_noise(tmp_path, rng):
    H = random_homography(rng, (480, 640))
    assert abs(np.linalg.det(H)) > 0.1
    errs = [corner_error(perturb_homography(H, (480, 640), rng, 4.0), H, (480, 640)) for _ in range(200)]
    assert 3.0 < np.mean(errs) < 6.5  # ~ sigma * sqrt(pi/2) * (mean of the refit)
    img = (rng.integers(0, 255, (120, 160))).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    pairs = random_pairs_from_folder(tmp_path, per_image=2)
    assert len(pairs) == 2 and pairs[0].image1 is None
    with pytest.raises(DataError, match="no images"):
        random_pairs_from_folder(tmp_path / "nothing" if (tmp_path / "nothing").mkdir() is None else tmp_path)


def test_homography_cache_is_keyed_by_images_and_warp(tmp_path):
    # Regression: the cache was keyed by the pair's name only. The same image placed second in
    # one folder and first in another gets another random H (one generator draws them in
    # order), and two folders can hold different images of the same name; both read features
    # cached for another warp or image, so the labels were wrong without any error.
    rng = np.random.default_rng(3)
    texture = cv2.resize(rng.integers(0, 255, (30, 40)).astype(np.uint8), (320, 240), interpolation=cv2.INTER_CUBIC)
    other = cv2.resize(rng.integers(0, 255, (30, 40)).astype(np.uint8), (320, 240), interpolation=cv2.INTER_CUBIC)
    both, alone, renamed = tmp_path / "both", tmp_path / "alone", tmp_path / "renamed"
    for d in (both, alone, renamed):
        d.mkdir()
    cv2.imwrite(str(both / "a.png"), other)
    cv2.imwrite(str(both / "b.png"), texture)
    cv2.imwrite(str(alone / "b.png"), texture)
    cv2.imwrite(str(renamed / "b.png"), other)
    cfg = FeatureConfig(max_keypoints=128)
    cache = tmp_path / "cache"
    ds_both = HomographyDataset(random_pairs_from_folder(both), "homography", cfg, cache)
    ds_alone = HomographyDataset(random_pairs_from_folder(alone), "homography", cfg, cache)
    ds_renamed = HomographyDataset(random_pairs_from_folder(renamed), "homography", cfg, cache)
    assert ds_both.pairs[1].name == ds_alone.pairs[0].name == ds_renamed.pairs[0].name == "b/rand0"
    assert not np.allclose(ds_both.pairs[1].H, ds_alone.pairs[0].H)

    def n_labels(ds, k):
        return int((ds.example(k, 128)[2] >= 0).sum())

    first = n_labels(ds_both, 1)
    assert first > 20
    # Read after the other folder's pair of the same name: its own warp and image, many labels.
    assert n_labels(ds_alone, 0) > 20
    f0_renamed = ds_renamed.features(0)[0]
    f0_other = ds_both.features(0)[0]  # the same image `other` under the name a.png
    np.testing.assert_array_equal(f0_renamed.kpts, f0_other.kpts)
    assert not np.array_equal(f0_renamed.kpts, ds_alone.features(0)[0].kpts)
    assert n_labels(ds_both, 1) == first  # its own cache entry is still read back
