"""Ground-truth matches of two keypoint sets, from depth + pose or from a homography.

Labels per keypoint (glue-factory's convention, used by :mod:`jaxglue.losses`):
``j >= 0`` matched, ``UNMATCHED = -1`` (has no correspondence: its dustbin is the target),
``IGNORE = -2`` (undecidable; excluded from the losses and the metrics).

From depth and pose (``gt_from_depth``; SuperGlue/glue-factory protocol):

1. Depth is sampled at the keypoints without mixing valid and invalid pixels; a keypoint
   without depth is IGNOREd (never called unmatched: SuperGlue's choice).
2. Each keypoint is warped into the other image with its depth and the true motion; it is
   *visible* if it lands in front of the camera, inside the image, on valid depth, and the
   depth there agrees with the warped depth to ``max_rel_depth_error`` (occlusion test).
3. dist[i, j] = max(|warp_0to1(p0_i) - p1_j|, |p0_i - warp_1to0(p1_j)|) in pixels for visible
   pairs (inf otherwise); positives are mutual nearest neighbours with dist < ``pos_th``.
4. A keypoint with depth that is not a positive is UNMATCHED if its warp lands farther than
   ``neg_th`` from every keypoint of the other image (this includes landing outside the
   image or behind the camera) or, with ``occluded_unmatched`` (the default), if it is
   occluded there; otherwise (between the thresholds) it is IGNOREd. With
   ``occluded_unmatched=False`` an occluded keypoint whose warp lands within ``neg_th`` of a
   keypoint is IGNOREd (the ``standard`` evaluation protocol's rule, :mod:`jaxglue.protocol`:
   the occlusion test itself can be wrong at depth edges).

Optional epipolar labels for keypoints without depth (``epipolar=True``, off by default):
SuperGlue's rule leaves them IGNOREd, so a model trained on it learns nothing about the
regions a depth sensor misses (far background, glass, dark surfaces), which are often what
fixes the rotation. With the true pose such a keypoint's ray over the depth range
[``depth_range_m``] is a segment in the other image; its one-directional distance to a keypoint
there is the distance to that segment (for a keypoint with depth it stays the exact warp
distance, kept whenever the warp lands in view and unoccluded). A pair that needs a segment
becomes a positive only when it is the mutual nearest, below ``pos_th``, and unambiguous (the
second-nearest of its row and of its column farther than ``neg_th``); a keypoint without depth
is UNMATCHED when nothing lies within ``neg_th`` of its segment. Distances that need a segment
are kept in ``dist`` only for positives (the projection loss must not pull towards a point that
merely lies on the line).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import checks
from jaxglue.padding import bucket_size, pad_rows
from jaxglue.estimation import rotation_error_deg
from jaxglue.geometry import (backproject, project, sample_depth, se3_apply, se3_inverse, warp_points_homography,
                              warp_points_with_depth)

UNMATCHED, IGNORE = -1, -2
_PAD_PX = -1.0e4   # position of padding keypoints: far outside every image, finite distances


class GroundTruth(NamedTuple):
    """matches0 [N] int32, matches1 [M] int32 (j / -1 / -2); dist [N, M] float32 pixels
    (inf where undefined): the reprojection distance the projection loss uses."""

    matches0: np.ndarray
    matches1: np.ndarray
    dist: np.ndarray

    @property
    def num_matches(self) -> int:
        return int(np.sum(self.matches0 >= 0))


def _pairwise(a, b):
    # per coordinate: a sum over a trailing axis of 2 is a scalar loop on XLA:CPU (prior.sqdist)
    dx, dy = a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1]
    return jnp.sqrt(dx * dx + dy * dy)


def _labels(dist, near0, near1, has0, has1, pos_th, allowed=None):
    """Mutual-nearest positives of `dist` below pos_th (and `allowed` [N, M] there, if given),
    then the UNMATCHED / IGNORE split."""
    N, M = dist.shape
    j_best = jnp.argmin(dist, 1)
    i_best = jnp.argmin(dist, 0)
    d_best = jnp.min(dist, 1)
    mutual0 = i_best[j_best] == jnp.arange(N)
    pos0 = mutual0 & (d_best < pos_th)
    if allowed is not None:
        pos0 = pos0 & allowed[jnp.arange(N), j_best]
    m0 = jnp.where(pos0, j_best, IGNORE)
    m0 = jnp.where(~pos0 & has0 & ~near0, UNMATCHED, m0)
    pos1 = jnp.zeros(M, bool).at[j_best].max(pos0)
    m1 = jnp.full(M, IGNORE).at[jnp.where(pos0, j_best, M)].set(jnp.arange(N), mode="drop")
    m1 = jnp.where(pos1, m1, IGNORE)
    m1 = jnp.where(~pos1 & has1 & ~near1, UNMATCHED, m1)
    return m0.astype(jnp.int32), m1.astype(jnp.int32)


def _segment_dist(a, b, q):
    """[N, M] pixel distance of points q [M, 2] to the segments a [N, 2] - b [N, 2]."""
    ax, ay, dx, dy = a[:, 0, None], a[:, 1, None], (b - a)[:, 0, None], (b - a)[:, 1, None]
    qx, qy = q[None, :, 0], q[None, :, 1]
    s = jnp.clip(((qx - ax) * dx + (qy - ay) * dy) / jnp.maximum(dx * dx + dy * dy, 1e-12), 0.0, 1.0)
    ex, ey = qx - ax - s * dx, qy - ay - s * dy
    return jnp.sqrt(ex * ex + ey * ey)


def _ray_segments(kp, Ka, Kb, T, z_near, z_far):
    """End points [N, 2], [N, 2] in image b of the rays of kp (image a) over z in
    [z_near, z_far] metres, and whether both lie in front of camera b [N] (then every point
    between does: depth in b is affine in z, so the image of the ray piece is that segment)."""
    ones = jnp.ones(kp.shape[0], kp.dtype)
    a, ok_a = project(Kb, se3_apply(T, backproject(Ka, kp, z_near * ones)))
    b, ok_b = project(Kb, se3_apply(T, backproject(Ka, kp, z_far * ones)))
    return a, b, ok_a & ok_b


def _second_smallest(x, axis):
    x = jnp.moveaxis(x, axis, -1)
    if x.shape[-1] < 2:  # one keypoint: nothing to confuse it with
        return jnp.full(x.shape[:-1], jnp.inf, x.dtype)
    return -jax.lax.top_k(-x, 2)[0][..., 1]


@partial(jax.jit, static_argnames=("depth_mode", "epipolar", "occluded_unmatched"))
def _gt_depth(kpts0, kpts1, depth0, depth1, K0, K1, T_01, pos_th, neg_th, max_rel, depth_mode,
              epipolar=False, z_near=0.3, z_far=100.0, occluded_unmatched=True, mask0=None, mask1=None):
    """mask0 [N], mask1 [M]: False for padding rows (bucketed keypoint counts, one compilation
    per bucket); a padding keypoint has no depth, no warp and no ray, so it never labels or
    blocks a real one."""
    H1, W1 = depth1.shape
    H0, W0 = depth0.shape
    mask0 = jnp.ones(kpts0.shape[0], bool) if mask0 is None else mask0
    mask1 = jnp.ones(kpts1.shape[0], bool) if mask1 is None else mask1
    z0, has0 = sample_depth(depth0, kpts0, depth_mode)
    z1, has1 = sample_depth(depth1, kpts1, depth_mode)
    has0, has1 = has0 & mask0, has1 & mask1
    T_10 = se3_inverse(T_01)

    def warp_into(kp, z, has, Ka, Kb, T, depth_b, Hb, Wb):
        w, zw, ok = warp_points_with_depth(kp, jnp.where(has, z, 0.0), Ka, Kb, T)
        inside = (w[:, 0] > -0.5) & (w[:, 0] < Wb - 0.5) & (w[:, 1] > -0.5) & (w[:, 1] < Hb - 0.5)
        zb, hasb = sample_depth(depth_b, w, "nearest")
        consistent = jnp.abs(zw - zb) <= max_rel * zb
        visible = ok & inside & hasb & consistent
        occluded = ok & inside & hasb & ~consistent
        return w, ok, visible, occluded, ok & inside & ~occluded

    w01, ok0, vis0, occ0, land0 = (x & mask0 if x.dtype == bool else x
                                   for x in warp_into(kpts0, z0, has0, K0, K1, T_01, depth1, H1, W1))
    w10, ok1, vis1, occ1, land1 = (x & mask1 if x.dtype == bool else x
                                   for x in warp_into(kpts1, z1, has1, K1, K0, T_10, depth0, H0, W0))
    d0 = _pairwise(w01, kpts1)           # [N, M] in image 1
    d1 = _pairwise(kpts0, w10)           # [N, M] in image 0
    inf = jnp.asarray(jnp.inf, d0.dtype)
    dist = jnp.where(vis0[:, None] & vis1[None, :], jnp.maximum(d0, d1), inf)
    # "near" = close to some keypoint of the other image in the one-directional distance
    # (an occluded keypoint is never "near" when occluded_unmatched: it becomes UNMATCHED)
    near0 = ok0 & (jnp.min(jnp.where(ok0[:, None], d0, inf), 1) <= neg_th)
    near1 = ok1 & (jnp.min(jnp.where(ok1[:, None], d1.T, inf), 1) <= neg_th)
    if occluded_unmatched:
        near0, near1 = near0 & ~occ0, near1 & ~occ1
    if not epipolar:
        m0, m1 = _labels(dist, near0, near1, has0, has1, pos_th)
        return m0, m1, dist
    a01, b01, seg0 = _ray_segments(kpts0, K0, K1, T_01, z_near, z_far)   # image-0 rays in image 1
    a10, b10, seg1 = _ray_segments(kpts1, K1, K0, T_10, z_near, z_far)
    e0 = _segment_dist(a01, b01, kpts1)                                    # [N, M] in image 1
    e1 = _segment_dist(a10, b10, kpts0).T                                  # [N, M] in image 0
    ray0, ray1 = ~has0 & seg0 & mask0, ~has1 & seg1 & mask1                # keypoints that use a segment
    t0 = jnp.where((has0 & land0)[:, None], d0, jnp.where(ray0[:, None], e0, inf))
    t1 = jnp.where((has1 & land1)[None, :], d1, jnp.where(ray1[None, :], e1, inf))
    uses_ray = ray0[:, None] | ray1[None, :]
    full = jnp.where(uses_ray, jnp.maximum(t0, t1), dist)
    unique = (_second_smallest(full, 1)[:, None] > neg_th) & (_second_smallest(full, 0)[None, :] > neg_th)
    near0e = jnp.where(ray0, jnp.min(e0, 1) <= neg_th, near0)
    near1e = jnp.where(ray1, jnp.min(e1, 0) <= neg_th, near1)
    m0, m1 = _labels(full, near0e, near1e, has0 | ray0, has1 | ray1, pos_th, ~uses_ray | unique)
    positive = m0[:, None] == jnp.arange(full.shape[1])[None, :]
    return m0, m1, jnp.where(uses_ray & ~positive, inf, full)


def _check_pair(kpts0, kpts1):
    dims: dict = {}
    k0 = np.asarray(kpts0, np.float32)
    k1 = np.asarray(kpts1, np.float32)
    checks.check_shape("kpts0", k0, ("N", 2), dims)
    checks.check_shape("kpts1", k1, ("M", 2), dims)
    checks.check_finite("kpts0", k0)
    checks.check_finite("kpts1", k1)
    return k0, k1


def _empty(n, m) -> GroundTruth:
    return GroundTruth(np.full(n, IGNORE, np.int32), np.full(m, IGNORE, np.int32),
                       np.full((n, m), np.inf, np.float32))


def gt_from_depth(kpts0, kpts1, depth0, depth1, K0, K1, T_01, pos_th: float = 3.0,
                  neg_th: float = 5.0, max_rel_depth_error: float = 0.05,
                  depth_mode: str = "nearest", epipolar: bool = False,
                  depth_range_m: tuple[float, float] = (0.3, 100.0),
                  occluded_unmatched: bool = True) -> GroundTruth:
    """Ground truth of an RGB-D pair.

    Args:
      kpts0: [N, 2], kpts1: [M, 2] pixels.  depth0, depth1: z-depth maps in metres (0 = none).
      K0, K1: [3, 3].  T_01: [4, 4] true motion, X_1 = R X_0 + t.
      pos_th, neg_th: pixels (3 and 5 as SuperGlue / glue-factory).
      max_rel_depth_error: occlusion test tolerance (relative).
      depth_mode: depth sampling at the keypoints ("nearest" avoids flying depth at edges).
      epipolar: also label keypoints without depth from their ray segments (module docstring).
      depth_range_m: (near, far) depth of those rays, metres.
      occluded_unmatched: an occluded keypoint is UNMATCHED (True, SuperGlue's training labels)
        or, when its warp lands within neg_th of a keypoint, IGNOREd (False; module docstring).

    Returns:
      GroundTruth (NumPy). Empty keypoint sets give empty labels.
    """
    near, far = depth_range_m
    if not (0 < near < far and math.isfinite(far)):
        raise ValueError(f"depth_range_m: expected 0 < near < far < inf (metres), got {depth_range_m!r}")
    k0, k1 = _check_pair(kpts0, kpts1)
    checks.check_intrinsics("K0", K0)
    checks.check_intrinsics("K1", K1)
    checks.check_pose("T_01", T_01)
    checks.check_depth("depth0", depth0)
    checks.check_depth("depth1", depth1)
    d0, d1 = np.asarray(depth0, np.float32), np.asarray(depth1, np.float32)
    if len(k0) == 0 or len(k1) == 0:
        return _empty(len(k0), len(k1))
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    n0, n1 = len(k0), len(k1)
    # pad to keypoint buckets: raw detector output has a different count per image, and one
    # compilation per (N, M) exhausted XLA's code memory mining 1000 pairs
    N, M = bucket_size(n0), bucket_size(n1)
    p0, p1 = pad_rows(k0, N, _PAD_PX), pad_rows(k1, M, _PAD_PX)
    mask0, mask1 = np.arange(N) < n0, np.arange(M) < n1
    m0, m1, dist = _gt_depth(f(p0), f(p1), f(d0), f(d1), f(K0), f(K1), f(T_01), pos_th, neg_th,
                             max_rel_depth_error, depth_mode, bool(epipolar), float(near), float(far),
                             bool(occluded_unmatched), jnp.asarray(mask0), jnp.asarray(mask1))
    return GroundTruth(np.asarray(m0)[:n0], np.asarray(m1)[:n1], np.asarray(dist)[:n0, :n1])


@jax.jit
def _gt_h(kpts0, kpts1, H, size0, size1, pos_th, neg_th):
    w01, ok0 = warp_points_homography(kpts0, H)
    w10, ok1 = warp_points_homography(kpts1, jnp.linalg.inv(H))

    def inside(w, ok, size):
        return ok & (w[:, 0] > -0.5) & (w[:, 0] < size[1] - 0.5) & (w[:, 1] > -0.5) & (w[:, 1] < size[0] - 0.5)

    vis0, vis1 = inside(w01, ok0, size1), inside(w10, ok1, size0)
    d0, d1 = _pairwise(w01, kpts1), _pairwise(kpts0, w10)
    inf = jnp.asarray(jnp.inf, d0.dtype)
    dist = jnp.where(vis0[:, None] & vis1[None, :], jnp.maximum(d0, d1), inf)
    near0 = vis0 & (jnp.min(d0, 1) <= neg_th)
    near1 = vis1 & (jnp.min(d1.T, 1) <= neg_th)
    has = jnp.ones(kpts0.shape[0], bool), jnp.ones(kpts1.shape[0], bool)
    m0, m1 = _labels(dist, near0, near1, *has, pos_th)
    return m0, m1, dist


def gt_from_homography(kpts0, kpts1, H_01, size0, size1, pos_th: float = 3.0,
                       neg_th: float = 5.0) -> GroundTruth:
    """Ground truth of a homography pair (x_1 ~ H_01 x_0); sizes (H, W) in pixels.

    Every keypoint has a defined correspondence, so nothing is ignored for lack of depth; a
    keypoint whose warp leaves the other image is UNMATCHED.
    """
    k0, k1 = _check_pair(kpts0, kpts1)
    checks.check_shape("H_01", np.asarray(H_01), (3, 3))
    checks.check_finite("H_01", np.asarray(H_01, np.float64))
    if len(k0) == 0 or len(k1) == 0:
        return _empty(len(k0), len(k1))
    m0, m1, dist = _gt_h(jnp.asarray(k0), jnp.asarray(k1), jnp.asarray(H_01, jnp.float32),
                         jnp.asarray(size0, jnp.float32), jnp.asarray(size1, jnp.float32), pos_th, neg_th)
    return GroundTruth(np.asarray(m0), np.asarray(m1), np.asarray(dist))


# ----------------------------------------------------------------------------- GT refinement

class RefineConfig(NamedTuple):
    """Settings of :func:`refine_relative_pose` (pixels, degrees, metres).

    search_px: a candidate correspondence must land within this distance of its GT prediction
      (the GT pose is trusted to this level; TUM's mocap error is ~0.4-1.3 deg = 4-12 px).
    ransac_px: PnP-RANSAC inlier threshold.  min_inliers: fewer inliers keep the GT pose.
    max_rot_deg, max_trans_m: a refined pose farther than this from the GT is rejected (the
      refinement corrects the GT, it must not replace it).
    """

    search_px: float = 12.0
    ransac_px: float = 2.0
    min_inliers: int = 30
    max_rot_deg: float = 2.0
    max_trans_m: float = 0.05


class Refinement(NamedTuple):
    """Result of :func:`refine_relative_pose`: T_01 [4, 4] (refined, or the input GT when not
    accepted), accepted, inliers, and the median reprojection error (px) of the inliers
    under the GT pose (err_before) and under T_01 (err_after); reason says why not accepted."""

    T_01: np.ndarray
    accepted: bool
    inliers: int
    err_before: float
    err_after: float
    reason: str


def _reprojection(X0: np.ndarray, T: np.ndarray, K1: np.ndarray) -> np.ndarray:
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    z = np.maximum(X1[:, 2:3], 1e-9)
    return (X1[:, :2] / z) * np.array([K1[0, 0], K1[1, 1]]) + np.array([K1[0, 2], K1[1, 2]])


def refine_relative_pose(kpts0, z0, kpts1, matches0, K0, K1, T_01,
                         cfg: RefineConfig = RefineConfig()) -> Refinement:
    """Re-estimate a pair's relative pose from correspondences that agree with the GT pose.

    For datasets whose GT poses are a few pixels off (TUM's motion capture: 0.4-1.3 deg on
    some pairs), labels at 3 px become unreliable. This corrects the pose per pair:

    1. candidates: the given correspondences (e.g. mutual-NN descriptor matches) whose first
       keypoint has depth and whose GT warp lands within ``cfg.search_px`` of the second;
    2. PnP-RANSAC (3-D points from depth in image 0, pixels in image 1, started at the GT
       pose) with threshold ``cfg.ransac_px``, then Levenberg-Marquardt on the inliers;
    3. accepted only with at least ``cfg.min_inliers`` inliers, within ``cfg.max_rot_deg`` /
       ``cfg.max_trans_m`` of the GT, and with a lower median inlier reprojection error than
       the GT pose gives on the same inliers. Otherwise the GT pose is returned unchanged.

    Args:
      kpts0: [N, 2], kpts1: [M, 2] pixels.  z0: [N] z-depth at kpts0 in metres (0 = none).
      matches0: [N] candidate index into kpts1 or -1.  K0, K1: [3, 3].
      T_01: [4, 4] GT motion (X_1 = R X_0 + t).

    Returns:
      :class:`Refinement` (NumPy, float64 pose).
    """
    k0, k1 = _check_pair(kpts0, kpts1)
    z0 = np.asarray(z0, np.float64)
    m0 = np.asarray(matches0)
    checks.check_shape("z0", z0, (len(k0),))
    checks.check_shape("matches0", m0, (len(k0),))
    checks.check_intrinsics("K0", K0)
    checks.check_intrinsics("K1", K1)
    checks.check_pose("T_01", T_01)
    T_gt, K0, K1 = (np.asarray(x, np.float64) for x in (T_01, K0, K1))
    i = np.nonzero((m0 >= 0) & (z0 > 0))[0]
    if len(i) < cfg.min_inliers:
        return Refinement(T_gt, False, 0, math.nan, math.nan, f"{len(i)} candidates with depth")
    p0, p1 = k0[i].astype(np.float64), k1[m0[i]].astype(np.float64)
    X0 = np.concatenate([(p0 - K0[:2, 2]) / np.diag(K0)[:2], np.ones((len(i), 1))], 1) * z0[i, None]
    near = np.linalg.norm(_reprojection(X0, T_gt, K1) - p1, axis=1) < cfg.search_px
    if near.sum() < cfg.min_inliers:
        return Refinement(T_gt, False, 0, math.nan, math.nan, f"{int(near.sum())} candidates near the GT prediction")
    X0, p1 = X0[near], p1[near]
    rvec, _ = cv2.Rodrigues(T_gt[:3, :3])
    tvec = T_gt[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X0, p1, K1, None, rvec.copy(), tvec, useExtrinsicGuess=True,
                                             iterationsCount=200, reprojectionError=cfg.ransac_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inl is None or len(inl) < cfg.min_inliers:
        return Refinement(T_gt, False, 0 if inl is None else len(inl), math.nan, math.nan, "PnP-RANSAC failed")
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X0[inl], p1[inl], K1, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    before = float(np.median(np.linalg.norm(_reprojection(X0[inl], T_gt, K1) - p1[inl], axis=1)))
    after = float(np.median(np.linalg.norm(_reprojection(X0[inl], T, K1) - p1[inl], axis=1)))
    rot = rotation_error_deg(T[:3, :3], T_gt[:3, :3])
    trans = float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))
    if rot > cfg.max_rot_deg or trans > cfg.max_trans_m:
        return Refinement(T_gt, False, len(inl), before, before, f"refined pose {rot:.2f} deg / {100 * trans:.1f} cm from GT")
    if not after < before:
        return Refinement(T_gt, False, len(inl), before, before, "no improvement")
    return Refinement(T, True, len(inl), before, after, "")
