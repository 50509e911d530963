"""Trajectories: TUM-format files, SE(3) alignment, ATE and RPE (and the same through evo).

A trajectory is ``(t [F] s, poses [F, 4, 4])`` of camera-to-world poses (float64). Files are
TUM format, ``timestamp tx ty tz qx qy qz qw`` per line, which ``evo_ape tum GT EST -a`` reads.

* ATE: RMSE of the position error after the least-squares rigid alignment of the estimate
  onto the GT (Umeyama, no scale: RGB-D odometry has metric scale).
* RPE over ``delta`` frames: for every pair (i, i + delta), E = (G_i^-1 G_j)^-1 (P_i^-1 P_j);
  RMSE of |t(E)| (m) and of the angle of R(E) (deg). ``delta_for_seconds`` picks the delta
  that spans one second at the trajectory's frame rate ("RPE per second"). This is evo's RPE
  with ``--delta DELTA --delta_unit f --all_pairs``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxglue.data.common import read_numeric_table


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> unit quaternion (x, y, z, w), w >= 0, float64 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def orthonormalized(poses: np.ndarray) -> np.ndarray:
    """Poses [F, 4, 4] with each rotation projected onto SO(3) (SVD). Readers that build
    rotations from quaternions in float32, and long chains of compositions, leave ~1e-7 of
    non-orthogonality, which evo's SO(3) check refuses."""
    out = np.array(poses, np.float64)
    U, _, Vt = np.linalg.svd(out[:, :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    out[:, :3, :3] = U @ Vt
    return out


def write_tum(path: str | Path, t: np.ndarray, poses: np.ndarray) -> Path:
    """Write camera-to-world poses [F, 4, 4] at times t [F] as a TUM trajectory file."""
    t, poses = np.asarray(t, np.float64), np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(t) != len(poses):
        raise ValueError(f"write_tum: expected t [F] and poses [F, 4, 4], got {t.shape} and {poses.shape}")
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera frame)"]
    for ti, T in zip(t, poses):
        q = rotmat_to_quat_xyzw(T[:3, :3])
        lines.append(f"{ti:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def quat_xyzw_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> [3, 3] rotation, float64."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file -> (t [F], camera-to-world poses [F, 4, 4]), float64."""
    rows = read_numeric_table(Path(path), 8)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for P, r in zip(poses, rows):
        P[:3, :3], P[:3, 3] = quat_xyzw_to_rotmat(r[4:8]), r[1:4]
    return rows[:, 0].copy(), poses


def align_rigid(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> np.ndarray:
    """[4, 4] S minimising sum |gt - S est|^2 over rigid S (Umeyama 1991 without scale).

    est_xyz, gt_xyz: [F, 3] positions of the same frames (F >= 3 for a unique answer)."""
    est_xyz, gt_xyz = np.asarray(est_xyz, np.float64), np.asarray(gt_xyz, np.float64)
    if est_xyz.shape != gt_xyz.shape or est_xyz.ndim != 2 or est_xyz.shape[1] != 3 or len(est_xyz) < 1:
        raise ValueError(f"align_rigid: expected two [F, 3] arrays, got {est_xyz.shape} and {gt_xyz.shape}")
    me, mg = est_xyz.mean(0), gt_xyz.mean(0)
    C = (gt_xyz - mg).T @ (est_xyz - me) / len(est_xyz)
    U, _, Vt = np.linalg.svd(C)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0
    S = np.eye(4)
    S[:3, :3] = U @ D @ Vt
    S[:3, 3] = mg - S[:3, :3] @ me
    return S


def ate_rmse(est: np.ndarray, gt: np.ndarray) -> float:
    """Absolute trajectory error (m): RMSE of positions after :func:`align_rigid`.

    est, gt: [F, 4, 4] camera-to-world poses of the same frames."""
    S = align_rigid(est[:, :3, 3], gt[:, :3, 3])
    aligned = est[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return float(np.sqrt(np.mean(np.sum((aligned - gt[:, :3, 3]) ** 2, 1))))


def delta_for_seconds(t: np.ndarray, seconds: float = 1.0) -> int:
    """Frames spanning `seconds` at the trajectory's median frame interval (>= 1)."""
    dt = float(np.median(np.diff(np.asarray(t, np.float64)))) if len(t) > 1 else seconds
    return max(1, int(round(seconds / dt))) if dt > 0 else 1


def rpe_rmse(est: np.ndarray, gt: np.ndarray, delta: int) -> tuple[float, float]:
    """(translation RMSE m, rotation RMSE deg) of the relative pose error over `delta` frames
    (all pairs (i, i + delta); NaN when the trajectory is shorter than delta + 1)."""
    n = len(est)
    if n <= delta:
        return math.nan, math.nan
    te, re = [], []
    for i in range(n - delta):
        j = i + delta
        E = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ (np.linalg.inv(est[i]) @ est[j])
        te.append(np.sum(E[:3, 3] ** 2))
        c = np.clip((np.trace(E[:3, :3]) - 1) / 2, -1.0, 1.0)
        re.append(math.degrees(math.acos(c)) ** 2)
    return float(np.sqrt(np.mean(te))), float(np.sqrt(np.mean(re)))


@dataclasses.dataclass(frozen=True)
class TrajectoryErrors:
    """ATE (m), RPE per `delta` frames (m, deg), and which tool computed them."""

    ate_m: float
    rpe_m: float
    rpe_deg: float
    delta_frames: int
    tool: str

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def trajectory_errors(t: np.ndarray, est: np.ndarray, gt: np.ndarray, seconds: float = 1.0) -> TrajectoryErrors:
    """ATE and RPE-per-`seconds` with this module's own implementation."""
    d = delta_for_seconds(t, seconds)
    rt, rr = rpe_rmse(est, gt, d)
    return TrajectoryErrors(ate_rmse(est, gt), rt, rr, d, "jaxglue.track.trajectory")


def evo_available() -> bool:
    try:
        import evo  # noqa: F401
    except ImportError:
        return False
    return True


def evo_errors(t: np.ndarray, est: np.ndarray, gt: np.ndarray, seconds: float = 1.0) -> TrajectoryErrors:
    """The same numbers computed by evo (``pip install 'jaxglue[track]'``): APE translation
    after SE(3) alignment and RPE (translation / rotation angle) with all pairs at delta frames."""
    from evo import __version__ as evo_version
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    t = np.asarray(t, np.float64)
    gt, est = orthonormalized(gt), orthonormalized(est)
    ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=t)
    e = PoseTrajectory3D(poses_se3=list(est), timestamps=t)
    e.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    d = delta_for_seconds(t, seconds)
    out = []
    if len(t) > d:
        e_raw = PoseTrajectory3D(poses_se3=list(est), timestamps=t)
        for rel in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
            rpe = metrics.RPE(rel, delta=d, delta_unit=metrics.Unit.frames, all_pairs=True)
            rpe.process_data((ref, e_raw))
            out.append(float(rpe.get_statistic(metrics.StatisticsType.rmse)))
    else:
        out = [math.nan, math.nan]
    return TrajectoryErrors(float(ape.get_statistic(metrics.StatisticsType.rmse)), out[0], out[1], d,
                            f"evo {evo_version}")
