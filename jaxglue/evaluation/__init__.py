"""Evaluation of matchers on a dataset split: the library behind ``evaluate.py``.

Every method sees the same pairs and the same keypoints (the dataset's cached features):

* each checkpoint, through :func:`jaxglue.match` (compiled once per keypoint bucket; the
  first call per bucket is reported as compile time, not as matching time);
* mutual nearest neighbour, OpenCV FLANN with Lowe's ratio test, and guided matching within
  r px of the prior's predicted position (the SLAM motion-model search) for each radius.

The protocol (:mod:`jaxglue.protocol`, ``EvalConfig.protocol``) fixes the keypoints, the GT
label rules and which wrong predictions are FPs; ``standard`` is the default.

Per pair and method: TP/FP/FN against the GT labels (:mod:`jaxglue.metrics`), at the model's
confidence threshold and over a threshold sweep (the F1 curve); label-free, the share of the
predicted matches that are epipolar-correct under the GT pose (or homography-correct) and
their number; the relative pose from the
matches (RANSAC essential matrix, :mod:`jaxglue.estimation`) or the homography and its corner
error; the time. Prior-using methods are also run with the prior rebuilt from the GT pose plus
a controlled error (``prior_noise`` levels), to show how each degrades with a worse IMU.

For RGB-D pairs the results are also reported per frame gap, with a ground-truth error proxy:
the median reprojection error, under the GT pose and depth, of the mutual-NN matches that
RANSAC keeps as inliers. Keypoint noise alone gives ~0.5-1 px; a larger value means the GT
pose (or calibration) is off and the 3 px GT labels of that gap are not trustworthy.

A pair whose frames cannot be read counts as a failure for every method (pose error inf); it
is listed in the results, never dropped.
"""

from __future__ import annotations

from jaxglue.evaluation.config import (MUTUAL_NN, POSE_THRESHOLDS, THRESHOLDS, EvalConfig, EvaluationError,
                                       NoiseLevel, parse_noise_levels)
from jaxglue.evaluation.job import (data_config_for, evaluate_checkpoints, evaluation_pairs, resolve_checkpoint,
                                    with_compute_dtypes)
from jaxglue.evaluation.report import markdown_table, summarise, write_outputs
from jaxglue.evaluation.run import (Method, back_to_back_ms, baseline_methods, evaluate, gt_error_proxy,
                                    homography_result, label_free_correct, method_threshold, model_method,
                                    pair_prior, pose_result, prior_from_pose)

__all__ = ["MUTUAL_NN", "POSE_THRESHOLDS", "THRESHOLDS", "EvalConfig", "EvaluationError", "Method", "NoiseLevel",
           "back_to_back_ms", "baseline_methods", "data_config_for", "evaluate", "evaluate_checkpoints",
           "evaluation_pairs", "gt_error_proxy", "homography_result", "label_free_correct", "markdown_table",
           "method_threshold", "model_method", "pair_prior", "parse_noise_levels", "pose_result", "prior_from_pose",
           "resolve_checkpoint", "summarise", "with_compute_dtypes", "write_outputs"]
