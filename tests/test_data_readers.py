"""Dataset readers on small folders written here in each exact format, and on ../shared/data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxglue import geometry as g
from jaxglue.data import DataError, read_eth3d, read_tum
from jaxglue.data.common import associate, interpolate_poses, ray_to_z


def write_tum_like(root: Path, n=5, eth3d=True, with_assoc=True, gt=True, t0=11873.252219439):
    """A tiny TUM/ETH3D folder: long timestamps, file names that differ from them, zero depth."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, depth, assoc, gt_rows = [], [], [], []
    for k in range(n):
        t = t0 + k / 27.0
        name = f"{t:.6f}.png"  # file names carry fewer digits than the list's timestamp
        img = np.full((48, 64, 3), 40 * k % 255, np.uint8)
        d = np.full((48, 64), 5000 * (1 + 0.1 * k), np.uint16)
        d[:5, :5] = 0  # holes
        cv2.imwrite(str(root / "rgb" / name), img)
        cv2.imwrite(str(root / "depth" / name), d)
        rgb.append(f"{t:.9f} rgb/{name}")
        depth.append(f"{t + 0.003:.9f} depth/{name}")
        assoc.append(f"{t:.6f} rgb/{name} {t + 0.003:.6f} depth/{name}")
    for k in range(-2, 2 * n + 2):
        t = t0 + k / 54.0
        q = g.rotmat_to_quat(g.so3_exp(np.array([0.0, 0.01 * k, 0.0], np.float32)), "xyzw")
        gt_rows.append(f"{t:.6f} {0.01 * k} 0 0 " + " ".join(f"{v:.7f}" for v in np.asarray(q)))
    (root / "rgb.txt").write_text("# color images\n# file: 'x.bag'\n# timestamp filename\n" + "\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("# depth maps\n# timestamp filename\n\n" + "\n".join(depth) + "\n")
    if with_assoc:
        (root / "associated.txt").write_text("\n".join(assoc) + "\n")
    if gt:
        (root / "groundtruth.txt").write_text("# ground truth\n# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt_rows) + "\n")
    if eth3d:
        (root / "calibration.txt").write_text("50.0 51.0 31.5 23.5\n")
        imu = [f"{t0 + k / 200.0:.6f} 0.01 0.02 0.03 0.1 9.8 0.2" for k in range(-10, 200)]
        (root / "imu.txt").write_text("# timestamp gx gy gz ax ay az\n" + "\n".join(imu) + "\n")
    return root


def test_eth3d_reader(tmp_path):
    write_tum_like(tmp_path / "seq_a")
    seqs = read_eth3d(tmp_path)
    assert [s.name for s in seqs] == ["seq_a"]
    s = seqs[0]
    assert len(s) == 5 and s.image_size == (48, 64)
    np.testing.assert_allclose(s.K, [[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    assert s.frames[2].image.name == f"{11873.252219439 + 2 / 27:.6f}.png"  # taken from the list
    d = s.depth(1)
    assert d.dtype == np.float32 and np.isclose(d[20, 20], 1.1) and d[0, 0] == 0
    assert s.imu is not None and s.imu.gyro.shape == (210, 3)
    # GT interpolated to image timestamps: ty = 0, tx = 0.01 * 54 * (t - t0)
    p = s.frames[3].pose
    np.testing.assert_allclose(p[0, 3], 0.01 * 54 * 3 / 27.0, atol=1e-6)
    assert any("T_cam_to_imu = I" in n for n in s.notes)


def test_association_when_associated_txt_missing(tmp_path):
    write_tum_like(tmp_path / "s", with_assoc=False)
    s = read_eth3d(tmp_path / "s")[0]
    assert len(s) == 5 and s.frames[0].depth.name == s.frames[0].image.name
    a = [(1.0, "a"), (1.03, "b"), (1.2, "c")]
    b = [(1.01, "x"), (1.025, "y"), (1.5, "z")]
    assert associate(a, b) == [(0, 0), (1, 1)]  # greedy closest first, one-to-one, < 0.02 s


def test_tum_reader_without_calibration_uses_table(tmp_path):
    root = write_tum_like(tmp_path / "rgbd_dataset_freiburg3_long_office", eth3d=False)
    s = read_tum(root)[0]
    np.testing.assert_allclose(s.K[0, 0], 535.4)
    assert s.dist is None  # fr3 is undistorted
    root1 = write_tum_like(tmp_path / "rgbd_dataset_freiburg1_xyz", eth3d=False)
    s1 = read_tum(root1)[0]
    assert s1.dist is not None and s1.image(0).shape == (48, 64)
    with pytest.raises(DataError, match="no calibration.txt and the folder name names no freiburg"):
        read_tum(write_tum_like(tmp_path / "mystery", eth3d=False))


def test_reader_errors_name_file_and_line(tmp_path):
    root = write_tum_like(tmp_path / "s")
    gt = (root / "groundtruth.txt").read_text().splitlines()
    gt[4] = "11873.3 0.0 0.0"  # too few columns
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt:5: expected at least 8 fields"):
        read_eth3d(root)
    root2 = write_tum_like(tmp_path / "s2")
    rows = (root2 / "imu.txt").read_text().splitlines()
    rows[5], rows[6] = rows[6], rows[5]
    (root2 / "imu.txt").write_text("\n".join(rows) + "\n")
    with pytest.raises(DataError, match="imu.txt: timestamps not strictly increasing"):
        read_eth3d(root2)
    root3 = write_tum_like(tmp_path / "s3")
    (root3 / "calibration.txt").write_text("fx fy cx cy\n")
    with pytest.raises(DataError, match=r"calibration.txt:1: expected numbers"):
        read_eth3d(root3)
    root4 = write_tum_like(tmp_path / "s4")
    gt = (root4 / "groundtruth.txt").read_text().splitlines()
    gt[3] = "11873.25 0 0 0 0 0 0 3.0"  # quaternion of norm 3
    (root4 / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt:4: quaternion .* norm 3.000"):
        read_eth3d(root4)
    root5 = write_tum_like(tmp_path / "s5")
    cv2.imwrite(str(root5 / "depth" / sorted(p.name for p in (root5 / "depth").iterdir())[0]),
                np.zeros((48, 64), np.uint8))
    with pytest.raises(DataError, match="depth must be a 16-bit PNG"):
        read_eth3d(root5)[0].depth(0)
    with pytest.raises(DataError, match="dataset folder not found"):
        read_eth3d(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no sequence folders found"):
        read_eth3d(tmp_path / "empty")


def test_pose_interpolation_and_gaps(x64):
    t = np.array([0.0, 1.0, 3.0])
    poses = np.stack([np.asarray(g.se3(g.so3_exp(np.array([0, 0, a])), [a, 0, 0])) for a in (0.0, 0.2, 0.6)])
    out = interpolate_poses(t, poses, np.array([0.5, 1.0, 2.0, -1.0, 4.0]), max_gap=1.5)
    np.testing.assert_allclose(out[0][:3, 3], [0.1, 0, 0], atol=1e-7)
    np.testing.assert_allclose(np.asarray(g.so3_log(out[0][:3, :3])), [0, 0, 0.1], atol=1e-6)
    np.testing.assert_allclose(out[1], poses[1])
    assert out[2] is None and out[3] is None and out[4] is None  # gap of 2 s > 1.5; outside


def test_ray_length_to_z():
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    ray = np.full((80, 100), 2.0, np.float32)
    z = ray_to_z(ray, K)
    assert np.isclose(z[40, 50], 2.0)
    x, y = (0 - 50) / 100, (0 - 40) / 100
    assert np.isclose(z[0, 0], 2.0 / np.sqrt(1 + x * x + y * y))


def test_real_tum_sample(shared_data):
    root = shared_data / "tum_fr1_rpy"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    s = read_tum(root)[0]
    assert len(s) == 90 and s.image_size == (480, 640)
    assert all(f.pose is not None for f in s.frames)  # SOURCE.md: all 90 frames have GT
    assert s.dist is not None  # fr1: distorted, undistorted on load
    d = s.depth(0)
    assert 0.3 < np.median(d[d > 0]) < 5.0 and (d == 0).any()
    # consecutive frames: mean ~3 deg / 0.4 cm per frame (SOURCE.md)
    e = [float(g.pose_error(s.frames[k].pose, s.frames[k + 1].pose)[0]) for k in range(0, 80, 10)]
    assert 0.5 < np.median(e) < 8
    from jaxglue.data.tum_format import read_tum_accelerometer

    acc = read_tum_accelerometer(root)
    assert acc.shape == (2704, 4)  # SOURCE.md: 2704 rows, |a| = 9.86 +- 0.67 m/s^2
    assert 9.5 < np.median(np.linalg.norm(acc[:, 1:], axis=1)) < 10.2


def test_real_euroc_sample(shared_data):
    from jaxglue.data import read_euroc_sequence
    from jaxglue.data.euroc import read_euroc_noise

    root = shared_data / "euroc_v101_micro"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    s = read_euroc_sequence(root)
    assert len(s) == 5 and s.image_size == (480, 752)
    np.testing.assert_allclose(s.K[0], [458.654, 0, 367.215])
    np.testing.assert_allclose(s.T_cam_to_imu[:3, 3], [-0.0216401454975, -0.064676986768, 0.00981073058949])
    assert s.imu is not None and s.imu.gyro.shape == (29120, 3)
    np.testing.assert_allclose(np.median(np.diff(s.imu.t)), 0.005, atol=1e-6)  # 200 Hz
    assert s.frames[0].pose is None  # the micro sample ships no GT for its images
    img = s.image(0)  # undistorted with the radtan coefficients
    assert img.shape == (480, 752) and img.dtype == np.uint8
    n = read_euroc_noise(root / "mav0" / "imu0" / "sensor.yaml")
    assert n.gyroscope_noise_density == 1.6968e-04 and n.accelerometer_random_walk == 3.0e-3
    # static MAV: the accelerometer reads ~g
    assert 9.5 < np.linalg.norm(s.imu.accel[:200].mean(0)) < 10.1
