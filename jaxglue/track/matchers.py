"""Every matcher the tracker can run, behind one call: ``matcher(feat_A, feat_B, prior, size)``.

A matcher takes the keyframe's and the new frame's :class:`~jaxglue.features.Features`, the
motion prior for the pair (a :class:`~jaxglue.prior.Prior` or None when the motion estimate is
missing, e.g. an IMU gap) and the image size (H, W), and returns ``matches0 [N_A]`` int (-1 =
unmatched). A matcher with ``takes_depth = True`` also gets ``depth=(z_A [N_A], z_B [N_B])``
(keypoint z-depths, 0 = none) and ``K`` [3, 3], so that its two passes fit a PnP pose. One
with ``takes_pad_to = True`` also gets ``pad_to`` (the tracker's fixed keypoint shape, see
``TrackerConfig.fixed_shape``). Names
(``MATCHERS``):

* ``jaxglue``: :func:`jaxglue.match` with the prior; when it is missing (an IMU gap),
  :func:`jaxglue.match_two_pass` (a PnP pose from a first pass without a prior, with the
  keypoints' depths, then its point prior; a fundamental matrix without depth).
* ``jaxglue-2pass``: the same model, never the motion prior: always
  :func:`jaxglue.match_two_pass` (tracking without an IMU).
* ``jaxglue-noprior``: the same model, always ``prior=None`` in one pass.
* ``mnn``: mutual nearest neighbour in descriptor space.
* ``flann``: FLANN 2-NN with Lowe's ratio test at 0.7 (not one-to-one).
* ``guided7`` / ``guided15``: nearest descriptor within 7 / 15 px of the prior's prediction
  (ratio 0.9); without a prior they have nothing to search around and match nothing.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxglue import baselines
from jaxglue.api import match as jaxglue_match
from jaxglue.features import Features
from jaxglue.model import MatcherParams
from jaxglue.prior import Prior
from jaxglue.two_pass import match_two_pass

MATCHERS = ("jaxglue", "jaxglue-2pass", "jaxglue-noprior", "mnn", "flann", "guided7", "guided15")
NEEDS_MODEL = ("jaxglue", "jaxglue-2pass", "jaxglue-noprior")


@dataclasses.dataclass(frozen=True)
class JaxglueMatcher:
    """The learned matcher. ``use_prior=False`` ignores the motion prior on every pair; a pair
    without one is matched in two passes (:func:`jaxglue.match_two_pass`) when ``two_pass``,
    else with ``prior=None``."""

    params: MatcherParams
    use_prior: bool = True
    threshold: float | None = None   # None: the model's match_threshold
    name: str = "jaxglue"
    two_pass: bool = True
    takes_depth = True
    takes_pad_to = True

    @property
    def uses_prior(self) -> bool:
        return self.use_prior

    @property
    def gates_by_prior(self) -> bool:
        """Whether TrackerConfig.prior_gate applies to its matches (the model given the prior)."""
        return self.use_prior

    def __call__(self, fa: Features, fb: Features, prior: Prior | None, size: tuple[int, int],
                 depth: tuple[np.ndarray, np.ndarray] | None = None, K: np.ndarray | None = None,
                 pad_to: int | None = None) -> np.ndarray:
        prior = prior if self.use_prior else None
        if prior is None and self.two_pass and self.params.config.uses_prior:
            geo = {} if depth is None or K is None else dict(depth=depth, K=(K, K))
            res, _ = match_two_pass(self.params, (fa.kpts, fb.kpts), (fa.desc, fb.desc), image_size=size,
                                    threshold=self.threshold, pad_to=pad_to, **geo)
        else:
            res = jaxglue_match(self.params, (fa.kpts, fb.kpts), (fa.desc, fb.desc), prior, image_size=size,
                                threshold=self.threshold, pad_to=pad_to)
        return np.asarray(res.matches0, np.int64)


@dataclasses.dataclass(frozen=True)
class DescriptorMatcher:
    """Mutual NN (``kind="mnn"``) or the FLANN ratio test (``kind="flann"``)."""

    kind: str
    name: str = ""
    uses_prior = False

    def __call__(self, fa: Features, fb: Features, prior: Prior | None, size: tuple[int, int]) -> np.ndarray:
        if self.kind == "mnn":
            return baselines.mutual_nearest_neighbour(fa.desc, fb.desc)
        return baselines.flann_ratio_match(fa.desc, fb.desc, ratio=0.7)


@dataclasses.dataclass(frozen=True)
class GuidedMatcher:
    """Nearest descriptor within ``radius_px`` of the prior's prediction of each keypoint."""

    radius_px: float
    name: str = ""
    uses_prior = True

    def __call__(self, fa: Features, fb: Features, prior: Prior | None, size: tuple[int, int]) -> np.ndarray:
        if prior is None:  # nothing to search around: the frame is left to the tracker's loss rule
            return np.full(len(fa.kpts), -1, np.int64)
        return baselines.guided_match(fa.desc, fb.desc, fb.kpts, np.asarray(prior.pred_AB),
                                      np.asarray(prior.valid_A), self.radius_px)


def make_matcher(name: str, params: MatcherParams | None = None, threshold: float | None = None):
    """The matcher called `name` (one of ``MATCHERS``); the two jaxglue ones need `params`."""
    if name not in MATCHERS:
        raise ValueError(f"matcher: unknown {name!r}; choose from {', '.join(MATCHERS)}")
    if name in NEEDS_MODEL:
        if params is None:
            raise ValueError(f"matcher {name!r}: needs model params (jaxglue.load(...))")
        return JaxglueMatcher(params, use_prior=name == "jaxglue", threshold=threshold, name=name,
                              two_pass=name != "jaxglue-noprior")
    if name in ("mnn", "flann"):
        return DescriptorMatcher(name, name=name)
    return GuidedMatcher(float(name.removeprefix("guided")), name=name)
