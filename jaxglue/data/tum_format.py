"""Readers for the TUM RGB-D folder format and its ETH3D SLAM extension.

Both layouts (see ``data_specs/tum_rgbd.md`` and ``data_specs/eth3d.md``)::

    <seq>/rgb.txt, depth.txt        "timestamp file" ('#' comments); file names taken as listed
    <seq>/associated.txt            "t_rgb rgb_file t_depth depth_file" (built with associate.py
                                    rules when missing)
    <seq>/groundtruth.txt           "timestamp tx ty tz qx qy qz qw", camera-to-world
    <seq>/calibration.txt           "fx fy cx cy" (ETH3D; optional for TUM: fr1/2/3 table)
    <seq>/imu.txt                   ETH3D: "timestamp gx gy gz ax ay az"
    <seq>/accelerometer.txt         TUM: "timestamp ax ay az" (no gyroscope)
    <seq>/camera_imu_extrinsics.txt optional (jaxglue): T_cam_to_imu, 12 or 16 numbers

Depth: uint16 PNG, value / 5000 = metres, 0 = invalid.
"""

from __future__ import annotations

import os
import re
from pathlib import Path, PurePath

import numpy as np

from jaxglue.data.common import (DataError, Frame, ImuData, Sequence, associate, check_increasing,
                                 interpolate_poses, load_image, parse_floats, read_calibration, read_extrinsics,
                                 read_numeric_table, read_rows, read_timestamped_files,
                                 read_trajectory, require_dir)

# TUM calibration page (OpenCV model): fx fy cx cy, k1 k2 p1 p2 k3
TUM_INTRINSICS = {
    "freiburg1": ((517.306408, 516.469215, 318.643040, 255.313989),
                  (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "freiburg2": ((520.908620, 521.007327, 325.141442, 249.701764),
                  (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
DEPTH_SCALE = 5000.0
GT_MAX_GAP = 0.05  # s: frames whose bracketing GT samples are farther apart get no pose


def tum_camera(name: str) -> str | None:
    """'freiburg1'/'freiburg2'/'freiburg3' from a folder name (…freiburg1_… or …fr1_…)."""
    m = re.search(r"(?:freiburg|fr)([123])(?![0-9])", name)
    return f"freiburg{m.group(1)}" if m else None


ALLOW_OUTSIDE_ENV = "JAXGLUE_ALLOW_OUTSIDE_PATHS"   # "1": list entries may leave the dataset folder


def _outside_allowed(allow: bool | None) -> bool:
    return bool(allow) if allow is not None else os.environ.get(ALLOW_OUTSIDE_ENV, "") == "1"


def check_inside(root: Path, name: str, where: str, allow: bool | None = None) -> str:
    """`name` (a file named in a list file, `where` = "file:line") if it stays inside the
    dataset folder `root`: relative and without ".." parts. An absolute path or one that climbs
    out reads files the dataset does not hold (a copied list, a hostile one): a DataError unless
    allowed (`allow=True`, or $JAXGLUE_ALLOW_OUTSIDE_PATHS=1)."""
    p = PurePath(name)
    if (p.is_absolute() or ".." in p.parts) and not _outside_allowed(allow):
        raise DataError(f"{where}: {name!r} leaves the dataset folder {root} (absolute or with '..'); list "
                        f"files must name files inside it (set {ALLOW_OUTSIDE_ENV}=1, or pass "
                        f"allow_outside_paths=True to the reader, to allow it)")
    return name


def read_associations(root: Path, allow_outside_paths: bool | None = None) -> list[tuple[float, str, float, str]]:
    """(t_rgb, rgb_file, t_depth, depth_file) from associated.txt, or associated like associate.py.
    File names must stay inside `root` (see :func:`check_inside`)."""
    assoc = root / "associated.txt"
    allow = allow_outside_paths
    if assoc.is_file():
        out = []
        for line, f in read_rows(assoc, 4):
            t_rgb, t_depth = parse_floats(assoc, 2, [f[0], f[2]], line)
            out.append((float(t_rgb), check_inside(root, f[1], f"{assoc}:{line}", allow), float(t_depth),
                        check_inside(root, f[3], f"{assoc}:{line}", allow)))
        return out
    rgb = read_timestamped_files(root / "rgb.txt")
    depth = read_timestamped_files(root / "depth.txt")
    for path, rows in ((root / "rgb.txt", rgb), (root / "depth.txt", depth)):
        for _, name in rows:
            check_inside(root, name, str(path), allow)
    return [(rgb[i][0], rgb[i][1], depth[j][0], depth[j][1]) for i, j in associate(rgb, depth)]


def _frames(root: Path, assoc, gt_name: str):
    """Frames with GT interpolated to the image times, notes, and the raw GT (or None)."""
    notes = []
    t_gt = poses = None
    t_img = np.array([a[0] for a in assoc])
    check_increasing(root / "associated.txt", t_img, "rgb timestamps")
    gt_path = root / gt_name
    if gt_path.is_file():
        t_gt, poses = read_trajectory(gt_path, "xyzw")
        interp = interpolate_poses(t_gt, poses, t_img, GT_MAX_GAP)
        missing = sum(p is None for p in interp)
        if missing:
            notes.append(f"{missing} of {len(assoc)} frames have no GT pose within {GT_MAX_GAP} s")
    else:
        interp = [None] * len(assoc)
        notes.append(f"no {gt_name}: frames have no GT pose (test sequence?)")
    frames = []
    for (t, rgb_file, _, depth_file), pose in zip(assoc, interp):
        frames.append(Frame(t, root / rgb_file, root / depth_file, pose))
    return frames, notes, (t_gt, poses)


def _image_size(root: Path, frames: list[Frame]) -> tuple[int, int]:
    if not frames:
        raise DataError(f"{root}: the sequence has no frames (associated.txt, or rgb.txt and depth.txt "
                        f"within 20 ms of each other, list none)")
    img = load_image(frames[0].image)
    return int(img.shape[0]), int(img.shape[1])


def _extrinsics(root: Path, notes: list[str]) -> np.ndarray:
    path = root / "camera_imu_extrinsics.txt"
    if path.is_file():
        return read_extrinsics(path)
    notes.append("no camera_imu_extrinsics.txt: IMU assumed aligned with the camera (T_cam_to_imu = I)")
    return np.eye(4)


def read_eth3d_sequence(root: Path, allow_outside_paths: bool | None = None) -> Sequence:
    """One ETH3D SLAM (or jaxglue synthetic) RGB-D sequence folder."""
    root = require_dir(root, "ETH3D sequence")
    for need in ("rgb", "depth", "calibration.txt"):
        if not (root / need).exists():
            raise DataError(f"{root}: not an ETH3D RGB-D folder (missing {need})")
    K = read_calibration(root / "calibration.txt")
    frames, notes, (gt_t, gt_poses) = _frames(root, read_associations(root, allow_outside_paths), "groundtruth.txt")
    imu = None
    if (root / "imu.txt").is_file():
        tab = read_numeric_table(root / "imu.txt", 7)
        check_increasing(root / "imu.txt", tab[:, 0])
        imu = ImuData(tab[:, 0], tab[:, 1:4], tab[:, 4:7])
    else:
        notes.append("no imu.txt: the prior's initial pose must come from GT + noise")
    T = _extrinsics(root, notes)
    g = None
    grav = root / "gravity.txt"  # jaxglue synthetic world: gravity in the GT world frame
    if grav.is_file():
        g = read_numeric_table(grav, 3)[0]
    return Sequence(root.name, root, frames, K, _image_size(root, frames), DEPTH_SCALE, "z", None, imu, T, g,
                    notes, gt_t, gt_poses)


def read_tum_sequence(root: Path, allow_outside_paths: bool | None = None) -> Sequence:
    """One TUM RGB-D sequence folder (rgbd_dataset_freiburgX_*)."""
    root = require_dir(root, "TUM RGB-D sequence")
    for need in ("rgb", "depth"):
        if not (root / need).is_dir():
            raise DataError(f"{root}: not a TUM RGB-D folder (missing {need}/)")
    notes: list[str] = []
    dist = None
    if (root / "calibration.txt").is_file():
        K = read_calibration(root / "calibration.txt")
        cam = tum_camera(root.name)
        if cam is not None and any(TUM_INTRINSICS[cam][1]):
            dist = np.array(TUM_INTRINSICS[cam][1])
            notes.append(f"{cam} images are distorted: undistorted on load with the TUM coefficients")
    else:
        cam = tum_camera(root.name)
        if cam is None:
            raise DataError(f"{root}: no calibration.txt and the folder name names no freiburg1/2/3 "
                            f"camera; add calibration.txt ('fx fy cx cy')")
        (fx, fy, cx, cy), d = TUM_INTRINSICS[cam]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        dist = np.array(d) if any(d) else None
        notes.append(f"intrinsics of {cam} from the TUM calibration table")
    frames, more, (gt_t, gt_poses) = _frames(root, read_associations(root, allow_outside_paths), "groundtruth.txt")
    notes += more
    notes.append("TUM has no gyroscope: use a perturbed GT pose or synthesised IMU for the prior")
    return Sequence(root.name, root, frames, K, _image_size(root, frames), DEPTH_SCALE, "z", dist, None,
                    np.eye(4), None, notes, gt_t, gt_poses)


def read_tum_accelerometer(root: Path) -> np.ndarray:
    """TUM ``accelerometer.txt`` -> [M, 4] (t, ax, ay, az) m/s^2 (Kinect axes)."""
    tab = read_numeric_table(Path(root) / "accelerometer.txt", 4)
    t = tab[:, 0]
    if np.any(np.diff(t) < 0):
        check_increasing(Path(root) / "accelerometer.txt", t)
    return tab


def find_sequences(root: Path, required: tuple[str, ...]) -> list[Path]:
    """`root` itself if it is a sequence (holds every `required` entry; a trailing "/" marks a
    folder), else its sequence subfolders (sorted)."""
    root = require_dir(root, "dataset")

    def missing(p: Path) -> list[str]:
        return [r for r in required if not ((p / r).is_dir() if r.endswith("/") else (p / r).is_file())]

    if not missing(root):
        return [root]
    subs = sorted(p for p in root.iterdir() if p.is_dir())
    seqs = [p for p in subs if not missing(p)]
    if not seqs:
        near = f"; e.g. {subs[0].name}/ lacks {', '.join(missing(subs[0]))}" if subs else "; it has no subfolders"
        raise DataError(f"{root}: no sequence folders found: neither it nor a subfolder holds "
                        f"{', '.join(required)} (it lacks {', '.join(missing(root))}{near})")
    return seqs


def read_eth3d(root: Path, allow_outside_paths: bool | None = None) -> list[Sequence]:
    """Every ETH3D-layout sequence in `root` (or `root` itself); list entries must stay inside
    their folder unless `allow_outside_paths` (None: $JAXGLUE_ALLOW_OUTSIDE_PATHS == "1")."""
    return [read_eth3d_sequence(p, allow_outside_paths) for p in
            find_sequences(root, ("calibration.txt", "rgb/"))]


def read_tum(root: Path, allow_outside_paths: bool | None = None) -> list[Sequence]:
    """Every TUM RGB-D sequence in `root` (or `root` itself); list entries as in read_eth3d."""
    return [read_tum_sequence(p, allow_outside_paths) for p in
            find_sequences(root, ("rgb.txt", "rgb/"))]
