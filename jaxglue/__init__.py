"""jaxglue: learned keypoint matching with an IMU/odometry motion prior, in JAX.

The functional core, in pipeline order:

* :mod:`jaxglue.imu` - IMU preintegration (Euler, midpoint, switched-linear-system) and the
  relative camera pose it predicts.
* :mod:`jaxglue.geometry` - SO(3)/SE(3), quaternions, the pinhole camera, depth sampling and
  the keypoint warp. Convention: ``T_AB`` maps camera-A points into camera B.
* :mod:`jaxglue.prior` - the spatial distribution prior: a :class:`Prior` carries where each
  keypoint is predicted in the other image; the model derives the squared distances.
* :mod:`jaxglue.uncertainty` - the motion's covariance propagated to a 2x2 width per keypoint
  (``prior_from_depth(..., pose_cov=...)``): a precise prior is a sharp bias, a poor one wide.
* :mod:`jaxglue.attention`, :mod:`jaxglue.sinkhorn` - attention with the log-prior and the
  log-space optimal transport; :mod:`jaxglue.model` composes them into the Flax matcher.
* :mod:`jaxglue.losses` - matching and projection losses.
* :mod:`jaxglue.precision` - the matrix products in float32 or bf16 (mixed precision, with
  gradients that stay on the CPU's bf16 units): ``MatcherConfig.compute_dtype``.

Around it: :mod:`jaxglue.training` (``train.py``), :mod:`jaxglue.evaluation` (``evaluate.py``)
with :mod:`jaxglue.estimation` (RANSAC pose / homography and their errors, AUC),
:mod:`jaxglue.baselines` (mutual NN, FLANN ratio test, guided search) and :mod:`jaxglue.viz`.

Entry points: ``jaxglue.init(config, key)``, ``jaxglue.load(path)`` (a model or run folder, or
"pretrained"), ``jaxglue.save(params, path)``, ``jaxglue.from_superglue(state_dict)``,
``jaxglue.match(params, kpts, desc, prior, image_size=...)``, and without a motion estimate
``jaxglue.match_two_pass(params, kpts, desc, image_size=...)`` (:mod:`jaxglue.two_pass`).
"""

from jaxglue import attention, checks, geometry, imu, losses, precision, prior, runtime, sinkhorn, uncertainty
from jaxglue.api import BUCKETS, MatchResult, init, match, match_batch, warmup
from jaxglue.checkpoint import load, save
from jaxglue.convert import from_superglue
from jaxglue.imu import Preintegrated, preintegrate, preintegrate_with_covariance, relative_pose_covariance
from jaxglue.model import Matcher, MatcherConfig, MatcherParams, PairBatch
from jaxglue.runtime import tune_allocator
from jaxglue.prior import (Prior, prior_from_depth, prior_from_epipolar, prior_from_fundamental,
                           prior_from_homography, prior_from_keypoint_depth, prior_from_warps)
from jaxglue.two_pass import TwoPassConfig, TwoPassInfo, match_two_pass
from jaxglue.uncertainty import pose_covariance
from jaxglue.version import __version__

__all__ = [
    "attention", "checks", "geometry", "imu", "losses", "precision", "prior", "sinkhorn", "uncertainty",
    "BUCKETS", "MatchResult", "init", "match", "match_batch", "match_two_pass", "TwoPassConfig", "TwoPassInfo",
    "warmup", "load", "save", "from_superglue",
    "Matcher", "MatcherConfig", "MatcherParams", "PairBatch",
    "Preintegrated", "preintegrate", "preintegrate_with_covariance", "relative_pose_covariance",
    "Prior", "prior_from_depth", "prior_from_epipolar", "prior_from_fundamental", "prior_from_homography",
    "prior_from_keypoint_depth",
    "prior_from_warps", "pose_covariance",
    "__version__",
]
