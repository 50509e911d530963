"""eval_oracle plugin: jaxglue with a per-keypoint prior width from the oracle's stated noise.

The oracle (../shared/tools/eval_oracle, read-only) perturbs the GT pose as
T = (Exp(w) R, t + dt), w ~ N(0, sigma_r^2 I3), dt ~ N(0, sigma_t^2 I3), and hands the plugin
``sigma_r_deg`` / ``sigma_t_m``: exactly the covariance convention of jaxglue.uncertainty.
This plugin states that covariance (``prior_from_depth(..., pose_cov=...)``), everything else
as the oracle's own ``jaxglue_plugin.match_depth`` (undistortion, score and descriptor
normalisation, ``JAXGLUE_CKPT`` / ``JAXGLUE_THRESHOLD``), whose helpers it reuses:

    python ../shared/tools/eval_oracle/eval_oracle.py ... \
        --plugin-path ../shared/tools/eval_oracle --plugin-path benchmarks \
        --matcher jaxglue=jaxglue_plugin:match_depth \
        --matcher jaxglue_cov=oracle_cov_plugin:match_depth_cov

``JAXGLUE_COV_SCALE`` (default 1) multiplies the stated variance: a mis-stated covariance.

``match_two_pass``: no motion estimate at all (the oracle's prior pose, intrinsics and depth are
not read): ``jaxglue.match_two_pass``, a fundamental matrix from the model's ``prior=None``
matches, then a second pass with its epipolar prior (``--matcher jaxglue_2pass=oracle_cov_plugin:match_two_pass``).
Only the keypoints are undistorted, as in every jaxglue row. ``match_two_pass_depth``: the same
with the oracle's depth maps (undistorted, sampled at the keypoints, nearest) and intrinsics, so
the geometry is a PnP pose and the second pass gets a point prior; the oracle's prior pose is
still not read (``--matcher jaxglue_2pass_d=oracle_cov_plugin:match_two_pass_depth``).
"""

from __future__ import annotations

import os

import numpy as np

import jaxglue_plugin as oracle  # the oracle's own plugin (on --plugin-path)


def match_depth_cov(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior):
    import jaxglue
    from jaxglue.uncertainty import pose_covariance

    n0, n1 = len(kpts0), len(kpts1)
    if n0 == 0 or n1 == 0:
        return np.full(n0, -1, np.int64)
    params = oracle.get_params("float32")
    size0 = (int(image_size0[0]), int(image_size0[1]))
    size1 = (int(image_size1[0]), int(image_size1[1]))
    k0, k1 = np.asarray(kpts0, np.float32), np.asarray(kpts1, np.float32)
    d0, d1 = prior["depth0"], prior["depth1"]
    if np.any(prior.get("dist0", 0)):
        k0 = oracle._undistort_points(k0, prior["K0"], prior["dist0"])
        d0 = oracle._undistort_depth(d0, prior["K0"], prior["dist0"])
    if np.any(prior.get("dist1", 0)):
        k1 = oracle._undistort_points(k1, prior["K1"], prior["dist1"])
        d1 = oracle._undistort_depth(d1, prior["K1"], prior["dist1"])
    cov = pose_covariance(float(prior["sigma_r_deg"]), float(prior["sigma_t_m"]))
    cov = cov * float(os.environ.get("JAXGLUE_COV_SCALE", "1"))
    pr = jaxglue.prior_from_depth(k0, k1, np.asarray(d0, np.float32), np.asarray(d1, np.float32),
                                  np.asarray(prior["K0"], np.float32), np.asarray(prior["K1"], np.float32),
                                  np.asarray(prior["T_AB_noisy"], np.float32), size0, size1,
                                  depth_mode="nearest", pose_cov=cov)
    s0 = oracle.normalise_scores(prior.get("scores0"), n0)
    s1 = oracle.normalise_scores(prior.get("scores1"), n1)
    r = jaxglue.match(params, (k0, k1), (oracle.normalise_descriptors(desc0), oracle.normalise_descriptors(desc1)),
                      pr, image_size=(size0, size1), scores=(s0, s1))
    return np.asarray(r.matches0, np.int64)


def match_two_pass(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior):
    return _two_pass(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior, with_depth=False)


def match_two_pass_depth(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior):
    return _two_pass(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior, with_depth=True)


def _variant(with_depth: bool, **fields):
    """A two-pass matcher with other TwoPassConfig fields (for A/B runs in one oracle call)."""
    def fn(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior):
        return _two_pass(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior, with_depth, fields)
    return fn


# first-pass matches above 0.2 feed RANSAC (default: the model's threshold); wider bands / widths
match_two_pass_t02 = _variant(False, first_threshold=0.2)
match_two_pass_t02_b4 = _variant(False, first_threshold=0.2, band_px=4.0)
match_two_pass_b4 = _variant(False, band_px=4.0)
# without the descriptors' mutual NN in RANSAC (the first version; default: with)
match_two_pass_no_nn = _variant(False, with_mutual_nn=False)
match_two_pass_depth_no_nn = _variant(True, with_mutual_nn=False)
match_two_pass_depth_t02 = _variant(True, first_threshold=0.2)
match_two_pass_depth_t02_wide = _variant(True, first_threshold=0.2, pose_std_deg=0.5, pose_std_m=0.01)
# the epipolar band with once to four times F's own line uncertainty (default: without)
match_two_pass_ls1 = _variant(False, line_std_scale=1.0)
match_two_pass_ls2 = _variant(False, line_std_scale=2.0)
match_two_pass_ls3 = _variant(False, line_std_scale=3.0)
match_two_pass_ls4 = _variant(False, line_std_scale=4.0)


def _two_pass(kpts0, kpts1, desc0, desc1, image_size0, image_size1, prior, with_depth, fields=None):
    import jaxglue
    from jaxglue.geometry import sample_depth

    n0, n1 = len(kpts0), len(kpts1)
    if n0 == 0 or n1 == 0:
        return np.full(n0, -1, np.int64)
    params = oracle.get_params("float32")
    prior = prior or {}
    size0 = (int(image_size0[0]), int(image_size0[1]))
    size1 = (int(image_size1[0]), int(image_size1[1]))
    k0, k1 = np.asarray(kpts0, np.float32), np.asarray(kpts1, np.float32)
    d0, d1 = prior.get("depth0"), prior.get("depth1")
    if np.any(prior.get("dist0", 0)):
        k0 = oracle._undistort_points(k0, prior["K0"], prior["dist0"])
        d0 = None if d0 is None else oracle._undistort_depth(d0, prior["K0"], prior["dist0"])
    if np.any(prior.get("dist1", 0)):
        k1 = oracle._undistort_points(k1, prior["K1"], prior["dist1"])
        d1 = None if d1 is None else oracle._undistort_depth(d1, prior["K1"], prior["dist1"])
    geo = {}
    if with_depth:
        z0 = np.asarray(sample_depth(np.asarray(d0, np.float32), k0, "nearest")[0], np.float32)
        z1 = np.asarray(sample_depth(np.asarray(d1, np.float32), k1, "nearest")[0], np.float32)
        geo = dict(depth=(np.nan_to_num(z0), np.nan_to_num(z1)),
                   K=(np.asarray(prior["K0"], np.float32), np.asarray(prior["K1"], np.float32)))
    s0 = oracle.normalise_scores(prior.get("scores0"), n0)
    s1 = oracle.normalise_scores(prior.get("scores1"), n1)
    r, _ = jaxglue.match_two_pass(params, (k0, k1),
                                  (oracle.normalise_descriptors(desc0), oracle.normalise_descriptors(desc1)),
                                  image_size=(size0, size1), scores=(s0, s1),
                                  config=jaxglue.TwoPassConfig(**(fields or {})), **geo)
    return np.asarray(r.matches0, np.int64)
