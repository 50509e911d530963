"""Evaluation settings: prior-noise levels, the F1 / pose confidence grids and EvalConfig."""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from jaxglue import estimation
from jaxglue.protocol import PROTOCOLS, Protocol, get_protocol

THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(20))   # F1-curve confidence thresholds
# confidences at which the models' relative pose is also estimated (one RANSAC each): F1 peaks
# at a higher confidence than pose accuracy does, which wants more matches
POSE_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.65, 0.7, 0.8)


class EvaluationError(RuntimeError):
    """Evaluation cannot run (the message says why and what to do)."""


class NoiseLevel(NamedTuple):
    """A prior quality: "dataset" (the pair's own prior: IMU, perturbed GT or noisy H) or the
    GT pose with exactly rot_deg of rotation and trans_cm of translation error."""

    name: str
    rot_deg: float | None = None
    trans_cm: float | None = None


def parse_noise_levels(text: str) -> list[NoiseLevel]:
    """ "dataset,0.5/1,1/2" -> levels; each item "dataset" or "ROT_DEG/TRANS_CM"."""
    out = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        if item in ("dataset", "imu"):
            out.append(NoiseLevel("dataset"))
            continue
        try:
            r, t = (float(v) for v in item.split("/"))
        except ValueError:
            raise ValueError(f"--prior-noise: expected 'dataset' or ROT_DEG/TRANS_CM items (e.g. "
                             f"'dataset,0.5/1,1/2'), got {item!r}") from None
        if r < 0 or t < 0 or not (math.isfinite(r) and math.isfinite(t)):
            raise ValueError(f"--prior-noise: levels must be non-negative numbers, got {item!r}")
        out.append(NoiseLevel(f"{r:g}deg/{t:g}cm", r, t))
    if not out:
        raise ValueError("--prior-noise: no levels given")
    return out


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    # model confidence for P/R/F1 and geometry; None = each model's own match_threshold (what
    # jaxglue.match uses by default), e.g. 0.65 for the shipped model, 0.2 for SuperGlue's
    threshold: float | None = None
    # the prior gate of every model (MatcherConfig.prior_gate; None = each model's own, 0 = off)
    prior_gate: float | None = None
    flann_ratio: float = 0.7
    guided_radii: tuple[float, ...] = (7.0, 15.0)
    guided_ratio: float = 0.9
    ransac_px: float = 1.0                 # essential matrix: 1 px / mean focal
    ransac_conf: float = 0.99999
    pose_estimator: str = "ransac"         # estimation.POSE_ESTIMATORS: SuperGlue's plain RANSAC
    homography_ransac_px: float = 3.0
    auc_thresholds: tuple[float, ...] = (5.0, 10.0, 20.0)
    homography_acc_px: tuple[float, ...] = (1.0, 3.0, 5.0)
    prior_noise: tuple[NoiseLevel, ...] = (NoiseLevel("dataset"),)
    # at the ROT/TRANS levels the prior also states the error's covariance (the isotropic one of
    # that RMS size, jaxglue.uncertainty.pose_covariance_for_error): per-keypoint widths
    prior_covariance: bool = False
    gt_support_px: float = 1.5             # a gap's GT is "supported" below this proxy error
    viz: int = 0                           # pictures per method
    without_prior: bool = True             # also run every prior model with prior=None (own row)
    # also run every prior model without a motion estimate in two passes (jaxglue.two_pass),
    # two rows: F from its prior=None matches, then that epipolar prior; and (RGB-D pairs)
    # a PnP pose from them with the keypoints' depths, then that point prior
    two_pass: bool = False
    timing_pairs: int = 10                 # pairs re-timed back to back (see evaluate)
    pose_repeats: int = 1                  # pose estimates per pair and method (see evaluate)
    protocol: str = "standard"             # jaxglue.protocol.PROTOCOLS: keypoints, labels, FP rule
    seed: int = 0

    def __post_init__(self):
        def need(ok, field, flag, what):
            if not ok:
                raise ValueError(f"EvalConfig.{field} ({flag}): expected {what}, got {getattr(self, field)!r}")

        def pos(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0

        need(self.threshold is None or isinstance(self.threshold, (int, float)) and not isinstance(self.threshold, bool)
             and 0 <= self.threshold < 1, "threshold", "--threshold",
             "a match confidence in [0, 1) (matching_scores are probabilities), or None for each model's own")
        need(self.prior_gate is None or isinstance(self.prior_gate, (int, float)) and not isinstance(self.prior_gate, bool)
             and math.isfinite(self.prior_gate) and self.prior_gate >= 0, "prior_gate", "--prior-gate",
             "a finite number >= 0 (a squared Mahalanobis distance; 0 = off), or None for each model's own")
        need(0 < self.flann_ratio <= 1, "flann_ratio", "flann_ratio", "a ratio in (0, 1]")
        need(0 < self.guided_ratio <= 1, "guided_ratio", "guided_ratio", "a ratio in (0, 1]")
        need(all(pos(r) for r in self.guided_radii), "guided_radii", "--guided-radius", "radii > 0 (pixels)")
        need(pos(self.ransac_px) and pos(self.homography_ransac_px), "ransac_px", "ransac_px", "> 0 pixels")
        need(0 < self.ransac_conf < 1, "ransac_conf", "ransac_conf", "a confidence in (0, 1)")
        need(self.pose_estimator in estimation.POSE_ESTIMATORS, "pose_estimator", "--pose-estimator",
             f"one of {sorted(estimation.POSE_ESTIMATORS)}")
        need(pos(self.gt_support_px), "gt_support_px", "--gt-support-px", "> 0 pixels")
        need(isinstance(self.viz, int) and self.viz >= 0, "viz", "--viz", "an int >= 0")
        need(isinstance(self.timing_pairs, int) and self.timing_pairs >= 0, "timing_pairs", "timing_pairs", "an int >= 0")
        need(isinstance(self.seed, int) and self.seed >= 0, "seed", "--seed", "an int >= 0")
        need(isinstance(self.pose_repeats, int) and not isinstance(self.pose_repeats, bool) and self.pose_repeats >= 1,
             "pose_repeats", "--pose-repeats", "an int >= 1")
        need(self.protocol in PROTOCOLS, "protocol", "--protocol", f"one of {', '.join(PROTOCOLS)}")

    @property
    def rules(self) -> Protocol:
        """The :class:`jaxglue.protocol.Protocol` named by ``protocol``."""
        return get_protocol(self.protocol)


MUTUAL_NN = "mutual NN"  # the baseline every rotation AUC is compared with (paired bootstrap)

