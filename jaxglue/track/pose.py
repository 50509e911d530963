"""The tracker's pose step: keyframe -> new camera motion from matches with depth on either side.

An RGB-D tracker has depth in both images. A match whose keyframe pixel has depth constrains the
motion by its projection into the new image (PnP, the forward direction); one whose new-frame
pixel has depth constrains it by its projection back into the keyframe (the reverse
direction). Sensors like the HoloLens' leave ~40 % of pixels without depth, and which pixels
differs between the frames, so using both directions recovers matches that a forward-only PnP
drops.

:func:`estimate_pose` scores up to three hypotheses over all matches (a match is an inlier when
either of its directions reprojects within the threshold) and keeps the one with the most
inliers, each polished by Levenberg-Marquardt on both directions' inliers:
  1. OpenCV's ``solvePnPRansac`` (AP3P samples) on the forward matches,
  2. the same on the reverse matches (the inverse motion), with ``two_sided``,
  3. the motion prediction itself (IMU or constant velocity), with ``prediction_hypothesis``:
     at an inlier ratio of ~10 % RANSAC's random samples rarely hold only inliers, while a
     VIO's prediction often lies within a few px of the pose.

Shapes: M matches; ``X_kf`` [M, 3] keyframe-camera points (m, NaN where the keyframe pixel has
no depth), ``X_new`` [M, 3] new-camera points (NaN: no depth), ``uv_kf`` / ``uv_new`` [M, 2]
pixels; poses T [4, 4] map keyframe-camera points to the new camera.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class PoseConfig:
    """How :func:`estimate_pose` works (the tracker passes its own settings)."""

    ransac_px: float = 3.0
    ransac_iterations: int = 200
    refine: bool = True               # LM on the inliers of both directions, re-counted
    prediction_hypothesis: bool = True
    two_sided: bool = True
    min_points: int = 6               # fewest points for a RANSAC run or an LM step
    # a hypothesis further than this from an IMU prediction is rejected (with gate=True): a
    # chi-square-free sanity gate, ~100x the IMU model's stated error over 0.3 s (0.03 deg, 6 mm),
    # that catches the RANSAC poses of a wrong, self-consistent set of matches
    gate_deg: float = 5.0
    gate_m: float = 0.15


def _focal(K: np.ndarray) -> np.ndarray:
    return np.array([K[0, 0], K[1, 1]])


def project(T: np.ndarray, X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pixels [M, 2], in front [M] bool) of points X [M, 3] moved by T [4, 4] into a camera K.
    Points behind the camera, or NaN, are not in front (their pixels are meaningless)."""
    return _pixels(X @ T[:3, :3].T + T[:3, 3], K)


def _pixels(P: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pixels [M, 2], in front [M] bool) of camera points P [M, 3]."""
    z = P[:, 2]
    front = np.isfinite(z) & (z > 1e-6)
    uv = P[:, :2] / np.where(front, z, 1.0)[:, None] * _focal(K) + K[:2, 2]
    return uv, front


def _inverse(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def inlier_masks(T: np.ndarray, X_kf: np.ndarray, X_new: np.ndarray, uv_kf: np.ndarray, uv_new: np.ndarray,
                 K: np.ndarray, px: float) -> tuple[np.ndarray, np.ndarray]:
    """(forward [M], reverse [M]) bool: the match's keyframe point reprojects into the new image
    within `px` of uv_new under T, and its new-frame point into the keyframe within `px` of
    uv_kf under T^-1."""
    uv_f, ok_f = project(T, X_kf, K)
    uv_b, ok_b = _pixels((X_new - T[:3, 3]) @ T[:3, :3], K)      # T^-1 without forming it
    with np.errstate(invalid="ignore"):
        fwd = ok_f & (np.einsum("ij,ij->i", uv_f - uv_new, uv_f - uv_new) < px * px)
        rev = ok_b & (np.einsum("ij,ij->i", uv_b - uv_kf, uv_b - uv_kf) < px * px)
    return fwd, rev


def _se3_update(xi: np.ndarray, T: np.ndarray) -> np.ndarray:
    """exp-like left update: rotation Rodrigues(xi[:3]), translation xi[3:], applied to T."""
    D = np.eye(4)
    D[:3, :3] = cv2.Rodrigues(np.ascontiguousarray(xi[:3]))[0]
    D[:3, 3] = xi[3:]
    return D @ T


def _camera_points(T: np.ndarray, X_f: np.ndarray, X_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p [F, 3] = T X_f in the new camera, q [B, 3] = T^-1 X_b in the keyframe camera)."""
    R, t = T[:3, :3], T[:3, 3]
    return X_f @ R.T + t, (X_b - t) @ R


def _stacked_residuals(p, q, uv_f, uv_b, K) -> np.ndarray:
    """[2F + 2B] reprojection residuals (px) of camera points p, q: u, v per point, forward first."""
    return np.concatenate([(_pixels(p, K)[0] - uv_f).ravel(), (_pixels(q, K)[0] - uv_b).ravel()])


def _residuals(T, X_f, uv_f, X_b, uv_b, K) -> np.ndarray:
    return _stacked_residuals(*_camera_points(T, X_f, X_b), uv_f, uv_b, K)


def _jacobian(R: np.ndarray, p: np.ndarray, q: np.ndarray, X_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[2F + 2B, 6] residual derivative from the camera points (see :func:`pose_jacobian`).

    Closed form per row: with a = d(pixel coordinate)/d(point), the forward row is
    (p x a, a) and the reverse row, with b = a R^T, is (b x X_b, -b)."""
    fx, fy = K[0, 0], K[1, 1]
    F, B = len(p), len(q)
    J = np.empty((2 * F + 2 * B, 6))
    iz = 1.0 / p[:, 2]
    Jf = J[:2 * F].reshape(F, 2, 6)
    # u row: a = (fx/z, 0, -fx x/z^2); v row: a = (0, fy/z, -fy y/z^2)
    au0, au2 = fx * iz, -fx * p[:, 0] * iz * iz
    av1, av2 = fy * iz, -fy * p[:, 1] * iz * iz
    px_, py_, pz_ = p[:, 0], p[:, 1], p[:, 2]
    Jf[:, 0, 0], Jf[:, 0, 1], Jf[:, 0, 2] = py_ * au2, pz_ * au0 - px_ * au2, -py_ * au0
    Jf[:, 0, 3], Jf[:, 0, 4], Jf[:, 0, 5] = au0, 0.0, au2
    Jf[:, 1, 0], Jf[:, 1, 1], Jf[:, 1, 2] = py_ * av2 - pz_ * av1, -px_ * av2, px_ * av1
    Jf[:, 1, 3], Jf[:, 1, 4], Jf[:, 1, 5] = 0.0, av1, av2
    iz = 1.0 / q[:, 2]
    bu = np.outer(fx * iz, R[:, 0]) + np.outer(-fx * q[:, 0] * iz * iz, R[:, 2])      # [B, 3]
    bv = np.outer(fy * iz, R[:, 1]) + np.outer(-fy * q[:, 1] * iz * iz, R[:, 2])
    Jb = J[2 * F:].reshape(B, 2, 6)
    for row, b in ((0, bu), (1, bv)):
        Jb[:, row, 0] = b[:, 1] * X_b[:, 2] - b[:, 2] * X_b[:, 1]
        Jb[:, row, 1] = b[:, 2] * X_b[:, 0] - b[:, 0] * X_b[:, 2]
        Jb[:, row, 2] = b[:, 0] * X_b[:, 1] - b[:, 1] * X_b[:, 0]
        Jb[:, row, 3:] = -b
    return J


def pose_jacobian(T: np.ndarray, X_f: np.ndarray, X_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[2F + 2B, 6] derivative of :func:`_residuals` with respect to the left update
    (rotation vector, translation) of :func:`_se3_update` at 0.

    Forward: p = R X + t moves to p + w x p + v.  Reverse: q = R^T (Y - t) moves, to first
    order, to q + R^T ([Y]x w - v)."""
    p, q = _camera_points(T, X_f, X_b)
    return _jacobian(T[:3, :3], p, q, X_b, K)


def refine_pose(T: np.ndarray, X_f: np.ndarray, uv_f: np.ndarray, X_b: np.ndarray, uv_b: np.ndarray,
                K: np.ndarray, iterations: int = 10) -> np.ndarray:
    """T [4, 4] refined by Levenberg-Marquardt on the forward pairs (X_f [F, 3] keyframe points,
    uv_f [F, 2] new pixels) and the reverse pairs (X_b [B, 3] new-frame points, uv_b [B, 2]
    keyframe pixels), minimising the summed squared reprojection error in px^2."""
    lam = 1e-3
    p, q = _camera_points(T, X_f, X_b)
    r = _stacked_residuals(p, q, uv_f, uv_b, K)
    cost = float(r @ r)
    for _ in range(iterations):
        J = _jacobian(T[:3, :3], p, q, X_b, K)     # p, q: the camera points at the current T
        A, g = J.T @ J, J.T @ r
        damp = np.diag(np.diag(A) + 1e-9)
        improved = False
        while lam < 1e8:
            step = np.linalg.solve(A + lam * damp, -g)
            T_new = _se3_update(step, T)
            p_new, q_new = _camera_points(T_new, X_f, X_b)
            r_new = _stacked_residuals(p_new, q_new, uv_f, uv_b, K)
            c_new = float(r_new @ r_new)
            if np.isfinite(c_new) and c_new < cost:
                improved, gain = True, cost - c_new
                T, p, q, r, cost, lam = T_new, p_new, q_new, r_new, c_new, max(lam / 3, 1e-7)
                break
            lam *= 4
        if not improved or gain < 1e-10 * max(cost, 1.0):
            break
    return T


def _polish(T, X_kf, X_new, uv_kf, uv_new, K, cfg: PoseConfig, rounds: int = 3, settled: dict | None = None):
    """(T, forward mask, reverse mask): LM on both directions' inliers, re-counted after each
    round, while the inliers do not shrink.

    settled: inlier sets that an earlier hypothesis of the same matches refined to a fixed point
    (LM on them re-counts to them), with that pose. Reaching one, this hypothesis would converge
    to the same pose and set, so that result is returned without the LM (filled in here)."""
    fwd, rev = inlier_masks(T, X_kf, X_new, uv_kf, uv_new, K, cfg.ransac_px)
    if not cfg.refine:
        return T, fwd, rev
    settled = {} if settled is None else settled
    for _ in range(rounds):
        key = (fwd.tobytes(), rev.tobytes())
        if key in settled:
            return settled[key], fwd, rev
        if fwd.sum() + rev.sum() < cfg.min_points:
            break
        T_new = refine_pose(T, X_kf[fwd], uv_new[fwd], X_new[rev], uv_kf[rev], K)
        f2, r2 = inlier_masks(T_new, X_kf, X_new, uv_kf, uv_new, K, cfg.ransac_px)
        if (f2 | r2).sum() < (fwd | rev).sum():
            break
        same = np.array_equal(f2, fwd) and np.array_equal(r2, rev)
        T, fwd, rev = T_new, f2, r2
        if same:
            settled[key] = T
            break
    return T, fwd, rev


def _ransac(X: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: PoseConfig) -> np.ndarray | None:
    """OpenCV's PnP-RANSAC on the rows of X [M, 3] with depth; T or None. The minimal solver is
    AP3P (3-4 ms for 200 iterations on 300 matches, against 12-14 ms for the iterative solver
    on 5-point samples); :func:`_polish` does the least squares."""
    ok = np.all(np.isfinite(X), 1)
    if ok.sum() < cfg.min_points:
        return None
    good, rvec, tvec, inl = cv2.solvePnPRansac(
        np.ascontiguousarray(X[ok]), np.ascontiguousarray(uv[ok]), K, None,
        iterationsCount=cfg.ransac_iterations, reprojectionError=cfg.ransac_px, confidence=0.999,
        flags=cv2.SOLVEPNP_AP3P)
    if not good or inl is None:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return T


def deviation(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(rotation deg, camera-centre m) between two keyframe -> new motions [4, 4]."""
    D = T[:3, :3] @ T_ref[:3, :3].T
    deg = float(np.degrees(np.arccos(np.clip((np.trace(D) - 1) / 2, -1.0, 1.0))))
    c, c_ref = -T[:3, :3].T @ T[:3, 3], -T_ref[:3, :3].T @ T_ref[:3, 3]
    return deg, float(np.linalg.norm(c - c_ref))


def estimate_pose(X_kf: np.ndarray, X_new: np.ndarray, uv_kf: np.ndarray, uv_new: np.ndarray, K: np.ndarray,
                  T_guess: np.ndarray, cfg: PoseConfig = PoseConfig(), gate: bool = False
                  ) -> tuple[np.ndarray | None, np.ndarray, str]:
    """(T [4, 4] keyframe -> new camera or None, inlier mask [M] bool, which hypothesis won:
    "forward" / "reverse" / "prediction"; "gated" when the gate rejected every hypothesis that
    had enough inliers; "" when none had) from M matches (shapes in the module docstring).
    A match is an inlier when either direction with depth reprojects within ``cfg.ransac_px``.

    gate: T_guess is a measurement (an IMU increment, not a constant-velocity guess): a
    hypothesis more than ``cfg.gate_deg`` / ``cfg.gate_m`` away from it is rejected."""
    X_kf, X_new = np.asarray(X_kf, np.float64), np.asarray(X_new, np.float64)
    uv_kf, uv_new = np.asarray(uv_kf, np.float64), np.asarray(uv_new, np.float64)
    K = np.asarray(K, np.float64)
    M = len(uv_kf)
    if not (X_kf.shape == X_new.shape == (M, 3) and uv_new.shape == (M, 2) and uv_kf.shape == (M, 2)):
        raise ValueError(f"estimate_pose: expected X_kf, X_new [M, 3] and uv_kf, uv_new [M, 2], got "
                         f"{X_kf.shape}, {X_new.shape}, {uv_kf.shape}, {uv_new.shape}")
    if not cfg.two_sided:
        X_new = np.full_like(X_new, np.nan)
    hypotheses = []
    T_f = _ransac(X_kf, uv_new, K, cfg)
    if T_f is not None:
        hypotheses.append(("forward", T_f))
    if cfg.two_sided:
        T_b = _ransac(X_new, uv_kf, K, cfg)
        if T_b is not None:
            hypotheses.append(("reverse", _inverse(T_b)))
    if cfg.prediction_hypothesis:
        hypotheses.append(("prediction", np.asarray(T_guess, np.float64)))
    best, gated = (None, np.zeros(M, bool), ""), False
    settled: dict = {}   # hypotheses that reach one inlier set end at one pose: polish it once
    for name, T in hypotheses:
        T, fwd, rev = _polish(T, X_kf, X_new, uv_kf, uv_new, K, cfg, settled=settled)
        inl = fwd | rev
        if gate and inl.sum() >= cfg.min_points:
            deg, m = deviation(T, T_guess)
            if deg > cfg.gate_deg or m > cfg.gate_m:
                gated = True
                continue
        if inl.sum() >= cfg.min_points and inl.sum() > best[1].sum():
            best = (T, inl, name)
    if best[0] is None and gated:
        return None, best[1], "gated"
    return best
