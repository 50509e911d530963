"""Reader for EuRoC MAV / ASL-format sequences (``<seq>/mav0/``): images, IMU, GT, extrinsics.

EuRoC has no depth maps, so its frames serve the depth-free (epipolar) prior, IMU checks and
pose evaluation, not depth-based GT matches. Layout (``data_specs/README.md``)::

    mav0/cam0/data.csv                "#timestamp [ns],filename"; images in cam0/data/
    mav0/cam0/sensor.yaml             T_BS (camera -> body = IMU), intrinsics, radtan distortion
    mav0/imu0/data.csv                "#timestamp [ns], w xyz [rad/s], a xyz [m/s^2]" (200 Hz)
    mav0/imu0/sensor.yaml             noise densities
    mav0/state_groundtruth_estimate0/data.csv   p, q (w x y z), v, b_w, b_a of the body (IMU)

The camera pose is T_WC = T_WB(IMU GT) @ T_BS(cam0).

A library-only reader: ``train.py`` / ``evaluate.py`` do not take EuRoC (no depth, so no
depth-based GT matches to train or score on); use it for the IMU and the epipolar prior::

    seq = read_euroc_sequence(Path("MH_01_easy"))
    prior = jaxglue.prior_from_epipolar(kpts_A, kpts_B, seq.K, seq.K, T_AB, seq.image_size, seq.image_size)
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from jaxglue.data.common import (DataError, Frame, ImuData, Sequence, check_increasing,
                                 interpolate_poses, parse_floats, pose_from_tq, read_rows, require_dir)
from jaxglue.imu import ImuNoise


def read_yaml_numbers(path: Path) -> dict[str, np.ndarray]:
    """The numeric fields of a Kalibr/EuRoC sensor.yaml (``key: value`` and ``key: [list]``,
    with ``T_BS: data: [...]`` flattened to ``T_BS``). Enough for these files; no YAML library."""
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    text = re.sub(r"#[^\n]*", "", path.read_text())
    out: dict[str, np.ndarray] = {}

    def numbers(key: str, items: list[str]) -> np.ndarray:
        try:
            vals = np.array([float(v) for v in items if v.strip()])
        except ValueError as e:
            raise DataError(f"{path}: {key}: expected numbers ({e})") from e
        if not np.all(np.isfinite(vals)):
            raise DataError(f"{path}: {key}: expected finite numbers, got {', '.join(i.strip() for i in items)[:80]}")
        return vals

    for m in re.finditer(r"^(\w+):\s*\n\s+cols:.*?\n\s+rows:.*?\n\s+data:\s*\[([^\]]*)\]", text, re.M | re.S):
        out[m.group(1)] = numbers(m.group(1), m.group(2).replace("\n", " ").split(","))
    for m in re.finditer(r"^(\w+):\s*\[([^\]]*)\]", text, re.M):
        out[m.group(1)] = numbers(m.group(1), m.group(2).split(","))
    for m in re.finditer(r"^(\w+):\s*([-+0-9.eE]+)\s*$", text, re.M):
        out[m.group(1)] = numbers(m.group(1), [m.group(2)])
    return out


def read_euroc_noise(path: Path) -> ImuNoise:
    y = read_yaml_numbers(path)
    try:
        return ImuNoise(float(y["gyroscope_noise_density"][0]), float(y["accelerometer_noise_density"][0]),
                        float(y["gyroscope_random_walk"][0]), float(y["accelerometer_random_walk"][0]))
    except KeyError as e:
        raise DataError(f"{path}: missing noise field {e}") from e


def read_euroc_sequence(root: Path, camera: str = "cam0") -> Sequence:
    root = require_dir(root, "EuRoC sequence")
    mav = root / "mav0" if (root / "mav0").is_dir() else root
    cam_dir = require_dir(mav / camera, f"EuRoC {camera}")
    y = read_yaml_numbers(cam_dir / "sensor.yaml")
    for key in ("T_BS", "intrinsics", "resolution"):
        if key not in y:
            raise DataError(f"{cam_dir / 'sensor.yaml'}: missing {key}")
    T_cam_to_imu = y["T_BS"].reshape(4, 4)  # camera -> body
    imu_yaml = mav / "imu0" / "sensor.yaml"
    if imu_yaml.is_file() and "T_BS" in (yi := read_yaml_numbers(imu_yaml)):
        T_cam_to_imu = np.linalg.inv(yi["T_BS"].reshape(4, 4)) @ T_cam_to_imu  # body -> IMU (I on EuRoC)
    fu, fv, cu, cv = y["intrinsics"][:4]
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]])
    dist = y.get("distortion_coefficients")
    W, H = (int(v) for v in y["resolution"][:2])
    rows = read_rows(cam_dir / "data.csv", 2, sep=",")
    t_img = np.array([parse_floats(cam_dir / "data.csv", 1, f[:1], line)[0] * 1e-9 for line, f in rows])
    check_increasing(cam_dir / "data.csv", t_img)
    notes: list[str] = ["EuRoC has no depth: use the epipolar prior; no depth-based GT matches"]
    imu = None
    imu_csv = mav / "imu0" / "data.csv"
    if imu_csv.is_file():
        tab = np.stack([parse_floats(imu_csv, 7, f[:7], line) for line, f in read_rows(imu_csv, 7, sep=",")])
        tab[:, 0] *= 1e-9
        check_increasing(imu_csv, tab[:, 0])
        imu = ImuData(tab[:, 0], tab[:, 1:4], tab[:, 4:7])
    gt_csv = mav / "state_groundtruth_estimate0" / "data.csv"
    gt_t = gt_poses = None
    if gt_csv.is_file():
        g_rows = read_rows(gt_csv, 8, sep=",")
        vals = np.stack([parse_floats(gt_csv, 8, f[:8], line) for line, f in g_rows])
        gt_t = vals[:, 0] * 1e-9
        check_increasing(gt_csv, gt_t)
        gt_poses = np.stack([pose_from_tq(v[1:4], v[4:8], "wxyz") @ T_cam_to_imu for v in vals])
        poses = interpolate_poses(gt_t, gt_poses, t_img, max_gap=0.05)
    else:
        poses = [None] * len(rows)
        notes.append("no state_groundtruth_estimate0/data.csv: frames have no GT pose")
    frames = [Frame(t, cam_dir / "data" / f[1], None, p) for (line, f), t, p in zip(rows, t_img, poses)]
    return Sequence(root.name, root, frames, K, (H, W), 1.0, "z", None if dist is None else np.asarray(dist),
                    imu, T_cam_to_imu, np.array([0.0, 0.0, -9.81]), notes, gt_t, gt_poses)
