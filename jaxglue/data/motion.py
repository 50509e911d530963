"""The initial motion estimate of a frame pair: from the IMU, or from a perturbed GT pose.

* :func:`imu_relative_pose` - the paper's path: preintegrate the IMU between the two frame
  times (zero biases unless given), take the IMU velocity at frame A from GT (training) and
  gravity in the GT world frame, and predict T_AB of the cameras.
* :func:`perturbed_relative_pose` - the paper's protocol for sequences without a usable IMU
  (TUM): the GT relative pose with zero-mean Gaussian rotation and translation noise of
  sigma = 0.01 * dt per axis (rad and m; dt = time between the frames in s).
* :func:`synthesize_imu` - IMU measurements computed from a GT trajectory (TUM has no
  gyroscope), so the IMU path can be exercised on any sequence with GT.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxglue import geometry, imu
from jaxglue.data.common import DataError, ImuData, Sequence, interpolate_poses

VELOCITY_STEP = 0.01  # s, half-width of the central difference for GT velocities


def gt_pose_at(seq: Sequence, t: np.ndarray) -> list[np.ndarray | None]:
    """Camera-to-world GT poses at times `t` (interpolated on the raw GT trajectory)."""
    if seq.gt_t is None:
        raise DataError(f"{seq.root}: no ground-truth trajectory")
    return interpolate_poses(seq.gt_t, seq.gt_poses, np.atleast_1d(np.asarray(t, np.float64)), max_gap=0.1)


def imu_state_at(seq: Sequence, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(R_world_imu [3, 3], v_world of the IMU origin [3] m/s) at time t from GT."""
    h = VELOCITY_STEP
    poses = gt_pose_at(seq, np.array([t - h, t, t + h]))
    if any(p is None for p in poses):
        raise DataError(f"{seq.root}: no GT around t = {t:.6f} for the IMU velocity")
    T_i2c = geometry.se3_inverse(seq.T_cam_to_imu)
    imu_poses = [np.asarray(p @ np.asarray(T_i2c)) for p in poses]  # IMU-to-world
    v = (imu_poses[2][:3, 3] - imu_poses[0][:3, 3]) / (2 * h)
    return imu_poses[1][:3, :3], v


def imu_relative_pose(seq: Sequence, i: int, j: int, method: str = "sls",
                      gyro_bias=None, accel_bias=None) -> np.ndarray:
    """T_AB (camera of frame i into camera of frame j) predicted by the IMU.  [4, 4] float64."""
    if seq.imu is None:
        raise DataError(f"{seq.root}: sequence has no IMU data (use perturbed_relative_pose)")
    g_w = seq.gravity_world
    if g_w is None:
        raise DataError(f"{seq.root}: gravity in the GT world frame is unknown "
                        f"(set seq.gravity_world, e.g. with data.common.estimate_gravity)")
    t_a, t_b = seq.frames[i].timestamp, seq.frames[j].timestamp
    win = imu.imu_window(seq.imu.t, seq.imu.gyro, seq.imu.accel, t_a, t_b)
    pre = imu.preintegrate(win.t.astype(np.float32), win.gyro.astype(np.float32),
                           win.accel.astype(np.float32), win.mask, gyro_bias, accel_bias, method)
    R_wi, v_w = imu_state_at(seq, t_a)
    T = imu.relative_pose(pre, (R_wi.T @ v_w).astype(np.float32), (R_wi.T @ g_w).astype(np.float32),
                          seq.T_cam_to_imu.astype(np.float32))
    return np.asarray(T, np.float64)


def gt_relative_pose(seq: Sequence, i: int, j: int) -> np.ndarray:
    """Ground-truth T_AB between frames i and j (camera i into camera j)."""
    a, b = seq.frames[i].pose, seq.frames[j].pose
    if a is None or b is None:
        raise DataError(f"{seq.root}: frame {i if a is None else j} has no GT pose")
    return np.linalg.inv(b) @ a


def perturbed_relative_pose(T_AB: np.ndarray, dt: float, rng: np.random.Generator,
                            sigma_per_s: float = 0.01) -> np.ndarray:
    """T_AB with Gaussian noise: rotation vector and translation, std sigma_per_s * dt per axis."""
    s = sigma_per_s * abs(dt)
    dR = np.asarray(geometry.so3_exp(rng.normal(0, s, 3).astype(np.float32)), np.float64)
    out = np.array(T_AB, np.float64)
    out[:3, :3] = dR @ out[:3, :3]
    out[:3, 3] = out[:3, 3] + rng.normal(0, s, 3)
    return out


def pose_with_error(T_AB: np.ndarray, rot_deg: float, trans_m: float, rng: np.random.Generator) -> np.ndarray:
    """T_AB with an error of exactly `rot_deg` degrees of rotation (about a random axis, applied
    on the left) and `trans_m` metres of translation (random direction): a controlled prior
    error for robustness studies."""
    def unit():
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    dR = np.asarray(geometry.so3_exp((np.radians(rot_deg) * unit()).astype(np.float32)), np.float64)
    out = np.array(T_AB, np.float64)
    out[:3, :3] = dR @ out[:3, :3]
    out[:3, 3] = out[:3, 3] + trans_m * unit()
    return out


@dataclasses.dataclass(frozen=True)
class PriorError:
    """How training perturbs the GT pose into a prior, and what covariance it states.

    mode "uniform": an error of exactly U(0, max_deg) degrees about a random axis and
      U(0, max_m) metres in a random direction (:func:`pose_with_error`).
    mode "loguniform": a zero-mean Gaussian error whose RMS rotation e is log-uniform in
      [min_deg, max_deg] and whose RMS translation is e * (max_m / max_deg) * logU(0.5, 2) --
      a precise IMU as often as a poor one, and translation not tied to rotation.
    covariance: with "loguniform", the prior also states the error's covariance (per-axis
      std = RMS / sqrt(3), :func:`jaxglue.uncertainty.pose_covariance`); a `misstated` share of
      pairs states it scaled by a factor logU(1/16, 4) in variance (std x 0.25 .. 2), so the
      model stays robust to an over- (or under-) confident IMU.
    """

    max_deg: float
    max_m: float
    mode: str = "uniform"
    min_deg: float = 0.05
    covariance: bool = False
    misstated: float = 0.2

    def __post_init__(self):
        if self.mode not in ("uniform", "loguniform"):
            raise ValueError(f"PriorError.mode: expected 'uniform' or 'loguniform', got {self.mode!r}")
        if self.covariance and self.mode != "loguniform":
            raise ValueError("PriorError.covariance: needs mode 'loguniform' (a Gaussian error has a covariance)")
        if self.mode == "loguniform" and not 0 < self.min_deg <= self.max_deg:
            raise ValueError(f"PriorError.min_deg: expected 0 < min_deg <= max_deg = {self.max_deg}, got {self.min_deg}")
        if not 0.0 <= self.misstated <= 1.0:
            raise ValueError(f"PriorError.misstated: expected a share in [0, 1], got {self.misstated!r}")

    def draw(self, T_AB: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        """(T_AB with a drawn error [4, 4], the stated [6, 6] covariance or None)."""
        if self.mode == "uniform":
            return pose_with_error(T_AB, rng.uniform(0, self.max_deg), rng.uniform(0, self.max_m), rng), None
        e_deg = float(np.exp(rng.uniform(np.log(self.min_deg), np.log(self.max_deg))))
        ratio = self.max_m / self.max_deg if self.max_deg > 0 else 0.0
        e_m = e_deg * ratio * float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        s_rot, s_t = np.radians(e_deg) / np.sqrt(3.0), e_m / np.sqrt(3.0)
        dtheta, dt = rng.normal(0, s_rot, 3), rng.normal(0, s_t, 3)
        out = np.array(T_AB, np.float64)
        out[:3, :3] = np.asarray(geometry.so3_exp(dtheta.astype(np.float32)), np.float64) @ out[:3, :3]
        out[:3, 3] = out[:3, 3] + dt
        if not self.covariance:
            return out, None
        var = np.array([s_rot ** 2] * 3 + [s_t ** 2] * 3)
        if rng.random() < self.misstated:
            var = var * float(np.exp(rng.uniform(np.log(1 / 16), np.log(4.0))))
        return out, np.diag(var).astype(np.float32)


def synthesize_imu(seq: Sequence, rate: float = 200.0, gravity=(0.0, 0.0, -9.81),
                   noise: imu.ImuNoise | None = None, rng: np.random.Generator | None = None) -> Sequence:
    """A copy of `seq` with IMU data computed from its GT trajectory (IMU = camera frame).

    omega from the relative rotation of consecutive GT samples, specific force
    f = R^T (p'' - g) from second differences of the GT positions (resampled at `rate`);
    white noise of `noise` densities if given. Sets T_cam_to_imu = I and gravity_world.
    """
    import dataclasses

    if seq.gt_t is None:
        raise DataError(f"{seq.root}: cannot synthesise IMU without ground truth")
    t = np.arange(seq.gt_t[0] + 0.02, seq.gt_t[-1] - 0.02, 1.0 / rate)
    poses = interpolate_poses(seq.gt_t, seq.gt_poses, t, max_gap=0.2)
    keep = np.array([p is not None for p in poses])
    t = t[keep]
    P = np.stack([p for p in poses if p is not None])
    R, p = P[:, :3, :3], P[:, :3, 3]
    h = 1.0 / rate
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
    w = np.asarray(geometry.so3_log(dR.astype(np.float32)), np.float64) / h  # between samples
    w = np.concatenate([w[:1], 0.5 * (w[1:] + w[:-1]), w[-1:]])
    acc = np.zeros_like(p)
    acc[1:-1] = (p[2:] - 2 * p[1:-1] + p[:-2]) / h**2
    acc[0], acc[-1] = acc[1], acc[-2]
    g = np.asarray(gravity, np.float64)
    f = np.einsum("nji,nj->ni", R, acc - g)
    if noise is not None:
        rng = rng or np.random.default_rng(0)
        w = w + rng.normal(0, noise.gyroscope_noise_density * np.sqrt(rate), w.shape)
        f = f + rng.normal(0, noise.accelerometer_noise_density * np.sqrt(rate), f.shape)
    notes = seq.notes + [f"IMU synthesised from GT at {rate:g} Hz"]
    return dataclasses.replace(seq, imu=ImuData(t, w, f), T_cam_to_imu=np.eye(4),
                               gravity_world=g, notes=notes)
