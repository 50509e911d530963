"""Reader for InteriorNet sequences (HD1-HD6 layout; see ``data_specs/interiornet.md``).

A sequence folder holds ``cam0/data.csv`` + ``cam0/data/*.png`` (RGB), ``depth0/data.csv`` +
``depth0/data/*.png`` (uint16 millimetres of *ray length*, converted to z-depth on load) and
the ground truth ``cam0_gt.visim`` (``timestamp_ns, px, py, pz, qw, qx, qy, qz``,
camera-to-world in an OpenGL camera frame: x right, y up, z backward), either in the folder
itself or in a ``velocity_angular_*`` subfolder (supereight2's repacked layout) together with
``imu0/data.csv``. Poses are converted to the OpenCV camera frame:
``R_cv = R_gl diag(1, -1, -1)``. Intrinsics: f = 600, c = (320, 240), 640x480, no distortion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxglue.data.common import (DataError, Frame, ImuData, Sequence, check_increasing,
                                 interpolate_poses, parse_floats, read_rows, read_trajectory,
                                 require_dir)

K_INTERIORNET = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1.0]])
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def _read_csv_list(path: Path) -> list[tuple[float, str]]:
    """EuRoC-style ``#timestamp [ns],filename`` -> [(seconds, filename)]."""
    out = []
    for line, f in read_rows(path, 2, sep=","):
        t = parse_floats(path, 1, f[:1], line)[0]
        out.append((t * 1e-9, f[1]))
    return out


def _gt_folder(root: Path) -> Path | None:
    if (root / "cam0_gt.visim").is_file():
        return root
    subs = sorted(p for p in root.glob("velocity_angular_*") if (p / "cam0_gt.visim").is_file())
    return subs[0] if subs else None


def read_interiornet_sequence(root: Path) -> Sequence:
    root = require_dir(root, "InteriorNet sequence")
    for need in ("cam0/data.csv", "depth0/data.csv"):
        if not (root / need).is_file():
            raise DataError(f"{root}: not an InteriorNet sequence (missing {need})")
    rgb = _read_csv_list(root / "cam0/data.csv")
    depth = {name: t for t, name in _read_csv_list(root / "depth0/data.csv")}
    t_img = np.array([t for t, _ in rgb])
    check_increasing(root / "cam0/data.csv", t_img)
    notes: list[str] = []
    gt_dir = _gt_folder(root)
    gt_t = gt_poses = None
    if gt_dir is not None:
        gt_t, gl = read_trajectory(gt_dir / "cam0_gt.visim", "wxyz", sep=",", time_scale=1e-9)
        gt_poses = gl.copy()
        gt_poses[:, :3, :3] = gl[:, :3, :3] @ GL_TO_CV
        poses = interpolate_poses(gt_t, gt_poses, t_img, max_gap=0.1)
    else:
        poses = [None] * len(rgb)
        notes.append("no cam0_gt.visim: frames have no GT pose")
    frames = []
    for (t, name), pose in zip(rgb, poses):
        if name not in depth:
            raise DataError(f"{root / 'depth0/data.csv'}: no depth entry for {name}")
        frames.append(Frame(t, root / "cam0" / "data" / name, root / "depth0" / "data" / name, pose))
    imu = None
    imu_csv = (gt_dir / "imu0" / "data.csv") if gt_dir is not None else None
    if imu_csv is not None and imu_csv.is_file():
        rows = read_rows(imu_csv, 7, sep=",")
        tab = np.stack([parse_floats(imu_csv, 7, f[:7], line) for line, f in rows])
        tab[:, 0] *= 1e-9
        check_increasing(imu_csv, tab[:, 0])
        imu = ImuData(tab[:, 0], tab[:, 1:4], tab[:, 4:7])
        notes.append("imu0/data.csv read as EuRoC columns (t ns, w xyz, a xyz); IMU assumed in the "
                     "camera frame and gravity unknown: estimate with data.common.estimate_gravity")
    return Sequence(root.name, root, frames, K_INTERIORNET.copy(), (480, 640), 1000.0, "ray", None, imu,
                    np.eye(4), None, notes, gt_t, gt_poses)


def read_interiornet(root: Path) -> list[Sequence]:
    """All sequences below `root` (any depth: scene/<light>_<t>_<t>/ folders)."""
    root = require_dir(root, "InteriorNet")
    if (root / "cam0" / "data.csv").is_file():
        return [read_interiornet_sequence(root)]
    seqs = sorted({p.parent.parent for p in root.glob("**/cam0/data.csv")})
    if not seqs:
        raise DataError(f"{root}: no InteriorNet sequences (no */cam0/data.csv below it)")
    return [read_interiornet_sequence(p) for p in seqs]
