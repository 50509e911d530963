"""The tracker's own motion prediction for the next frame (never the ground truth itself).

Two models, both giving the predicted camera-to-world pose of the new frame from the
tracker's estimates:

* :class:`ConstantVelocity` - the last estimated inter-frame motion again, scaled to the new
  frame's time step (what a VO front end without an IMU does).
* :class:`ImuIncrement` - an IMU-grade increment: the GT motion between the previous and the
  new frame plus an error drawn from a stated IMU model. The white-noise part comes from the
  9x9 preintegration covariance of :func:`jaxglue.preintegrate_with_covariance` over IMU samples
  synthesised from the GT trajectory (``data.motion.synthesize_imu``); on top of it a residual
  gyro bias (fixed direction per run, ``gyro_bias_dps``) and a velocity error
  (``velocity_error_mps``, a new direction per frame) that the preintegration cannot see. The
  increment is applied to the tracker's *estimated* previous pose, so drift feeds back into the
  prior exactly as in a VIO front end.

:class:`ImuIncrement` also states the covariance of its error (``predict_with_covariance``), and
:func:`keyframe_pose_covariance` carries it to the keyframe -> new-frame motion that the prior
warps with, in :mod:`jaxglue.uncertainty`'s convention; the tracker passes it to
``prior_from_depth(pose_cov=...)`` when ``TrackerConfig.prior_covariance`` is set.

Poses are camera-to-world [4, 4] float64 (X_w = R X_c + t), the OpenCV camera frame.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from jaxglue import imu
from jaxglue.geometry import hat
from jaxglue.data.common import Sequence
from jaxglue.data.motion import synthesize_imu


def _exp(phi: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(phi, np.float64).reshape(3, 1))[0]


def _log(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.ascontiguousarray(R, np.float64))[0].ravel()


def keyframe_pose_covariance(increment: np.ndarray, T_AB: np.ndarray, cov_increment: np.ndarray) -> np.ndarray:
    """Covariance [6, 6] of the keyframe -> new-frame motion from the increment's error.

    The new pose is ``pose_prev @ N`` with the increment N = (R_n, t_n) [4, 4] perturbed as
    (R_n Exp(phi), t_n + p), e = [phi, p] ~ N(0, cov_increment) (rad, m; the right
    perturbation of :class:`ImuIncrement`). Then T_AB = N^-1 T_prev,A becomes exactly
    (Exp(-phi) R_AB, Exp(-phi)(t_AB - R_n^T p)), i.e. to first order, in
    :func:`jaxglue.uncertainty.perturb_pose`'s convention (Exp(dtheta) R, t + dt)::

        dtheta = -phi,    dt = [t_AB]x phi - R_n^T p

    Args:
      increment: [4, 4] N, the new camera in the previous one.
      T_AB: [4, 4] keyframe camera -> new camera (X_B = R X_A + t).
      cov_increment: [6, 6] over [phi, p].
    Returns:
      [6, 6] over (rotation vector rad, translation m) of T_AB.
    """
    J = np.zeros((6, 6))
    J[:3, :3] = -np.eye(3)
    J[3:, :3] = np.asarray(hat(np.asarray(T_AB, np.float64)[:3, 3]), np.float64)
    J[3:, 3:] = -np.asarray(increment, np.float64)[:3, :3].T
    C = J @ np.asarray(cov_increment, np.float64) @ J.T
    return 0.5 * (C + C.T)


def scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """T^s for a rigid motion [4, 4] (rotation by s times its angle, translation scaled)."""
    out = np.eye(4)
    out[:3, :3] = _exp(s * _log(T[:3, :3]))
    out[:3, 3] = s * T[:3, 3]
    return out


@dataclasses.dataclass(frozen=True)
class ImuModel:
    """The IMU error model of :class:`ImuIncrement` (defaults: a consumer MEMS IMU in a VIO
    whose gyro bias is estimated to 0.1 deg/s and velocity to 2 cm/s)."""

    gyro_noise_density: float = imu.EUROC_NOISE.gyroscope_noise_density      # rad / s / sqrt(Hz)
    accel_noise_density: float = imu.EUROC_NOISE.accelerometer_noise_density  # m / s^2 / sqrt(Hz)
    gyro_bias_dps: float = 0.1        # residual gyro bias, deg / s
    velocity_error_mps: float = 0.02  # error of the velocity the increment starts from, m / s
    rate_hz: float = 200.0            # synthesised IMU rate
    seed: int = 0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "seed":
                continue
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0 or (f.name == "rate_hz" and v == 0):
                raise ValueError(f"ImuModel.{f.name}: expected a finite number >= 0 (rate > 0), got {v!r}")


class ConstantVelocity:
    """Predict the new pose by repeating the last estimated motion (identity at the start)."""

    name = "constant-velocity"

    def predict_with_covariance(self, poses, times, t_new, k_prev, k_new) -> tuple[np.ndarray, None]:
        """(predicted pose, None): a constant-velocity guess states no covariance."""
        return self.predict(poses, times, t_new, k_prev, k_new), None

    def predict(self, poses: list[np.ndarray], times: list[float], t_new: float, k_prev: int, k_new: int
                ) -> np.ndarray:
        """poses/times: the tracker's estimates so far (camera-to-world, seconds)."""
        if len(poses) < 2:
            return poses[-1].copy()
        step = np.linalg.inv(poses[-2]) @ poses[-1]   # last motion, in the previous camera
        dt_last = times[-1] - times[-2]
        s = (t_new - times[-1]) / dt_last if dt_last > 0 else 1.0
        return poses[-1] @ scale_motion(step, s)


class ImuIncrement:
    """GT increment between the previous and the new frame plus the error of :class:`ImuModel`."""

    name = "imu"

    def __init__(self, seq: Sequence, model: ImuModel = ImuModel()):
        if seq.gt_t is None:
            raise ValueError(f"motion 'imu': sequence {seq.name} has no GT trajectory (the increment is GT plus "
                             f"IMU-model noise); use motion='constant-velocity'")
        self.seq, self.model = seq, model
        self.synth = synthesize_imu(seq, rate=model.rate_hz)   # exact samples; noise enters via the covariance
        self.rng = np.random.default_rng(model.seed)
        axis = self.rng.normal(size=3)
        self.bias = np.deg2rad(model.gyro_bias_dps) * axis / np.linalg.norm(axis)   # rad / s, fixed per run
        self.noise = imu.ImuNoise(gyroscope_noise_density=model.gyro_noise_density,
                                  accelerometer_noise_density=model.accel_noise_density)

    def increment_covariance(self, t_a: float, t_b: float) -> np.ndarray:
        """9x9 preintegration covariance over [t_a, t_b] ([dphi, dv, dp] blocks, rad^2 / m^2)."""
        d = self.synth.imu
        # the synthesised samples stop 20 ms inside the GT span (finite differences): clip to them
        t_a, t_b = max(t_a, float(d.t[0])), min(t_b, float(d.t[-1]))
        if t_b <= t_a:
            return np.zeros((9, 9))
        win = imu.imu_window(d.t, d.gyro, d.accel, t_a, t_b)
        _, cov = imu.preintegrate_with_covariance(win.t.astype(np.float32), win.gyro.astype(np.float32),
                                                  win.accel.astype(np.float32), self.noise, mask=win.mask)
        cov = np.asarray(cov, np.float64)
        return 0.5 * (cov + cov.T)

    def error_covariance(self, cov9: np.ndarray, dt: float) -> np.ndarray:
        """[6, 6] covariance over [phi, p] of the increment's error (rad, m): the white-noise
        blocks of the preintegration covariance plus the residual gyro bias and velocity error,
        each of the stated size in a direction the tracker does not know (variance size^2 / 3
        per axis)."""
        idx = np.r_[0:3, 6:9]
        C = np.asarray(cov9, np.float64)[np.ix_(idx, idx)].copy()
        C[:3, :3] += (np.deg2rad(self.model.gyro_bias_dps) * dt) ** 2 / 3 * np.eye(3)
        C[3:, 3:] += (self.model.velocity_error_mps * dt) ** 2 / 3 * np.eye(3)
        return C

    def predict(self, poses: list[np.ndarray], times: list[float], t_new: float, k_prev: int, k_new: int
                ) -> np.ndarray:
        return self.predict_with_covariance(poses, times, t_new, k_prev, k_new)[0]

    def predict_with_covariance(self, poses: list[np.ndarray], times: list[float], t_new: float, k_prev: int,
                                k_new: int) -> tuple[np.ndarray, np.ndarray]:
        """(predicted camera-to-world pose [4, 4], its error covariance [6, 6] over [phi, p] of
        the increment, see :meth:`error_covariance`)."""
        fr = self.seq.frames
        if fr[k_prev].pose is None or fr[k_new].pose is None:
            raise ValueError(f"motion 'imu': frames {k_prev} and {k_new} of {self.seq.name} need GT poses (the "
                             f"increment is GT plus IMU-model noise)")
        rel = np.linalg.inv(fr[k_prev].pose) @ fr[k_new].pose    # new camera in the previous one (GT)
        dt = t_new - times[-1]
        cov = self.increment_covariance(times[-1], t_new)
        white = self.rng.multivariate_normal(np.zeros(9), cov + 1e-18 * np.eye(9))
        v_dir = self.rng.normal(size=3)
        v_err = self.model.velocity_error_mps * v_dir / np.linalg.norm(v_dir)
        dphi = white[:3] + self.bias * dt
        dp = white[6:] + v_err * dt
        noisy = np.eye(4)
        noisy[:3, :3] = rel[:3, :3] @ _exp(dphi)   # right perturbation, as the covariance's error state
        noisy[:3, 3] = rel[:3, 3] + dp
        return poses[-1] @ noisy, self.error_covariance(cov, dt)


def make_motion(name: str, seq: Sequence, model: ImuModel = ImuModel()):
    if name == "constant-velocity":
        return ConstantVelocity()
    if name == "imu":
        return ImuIncrement(seq, model)
    raise ValueError(f"motion: expected 'imu' or 'constant-velocity', got {name!r}")
