"""Named evaluation protocols: which keypoints a matcher sees, how GT labels are made, and
which wrong predictions count as false positives.

Two defensible protocols give different numbers for the same matcher (docs/evaluation.md
measures each factor's share), so every table names the one it used:

``standard`` (``evaluate.py``'s default; the independent evaluation's rules)
    keypoints   the detector's own top-N by response: no NMS, no random fill-in points
                (duplicate positions with other orientations stay, as ``cv2.SIFT`` returns them)
    labels      depth + GT pose at 3 px, mutual nearest; unmatched = valid depth and more than
                5 px from every keypoint of the other image; occlusion test at 10 % relative
                depth; an occluded keypoint within 5 px of a keypoint is ignored
    counting    a wrong prediction that touches an ignored keypoint on *either* side is neither
                TP nor FP

``project`` (what training uses and what this project reported before 2026-12-19)
    keypoints   4-px greedy NMS, top-N, padded to exactly N with random points (score 0)
    labels      as above but occlusion test at 5 % and every occluded keypoint unmatched
    counting    only A's label decides (glue-factory's matcher metrics): a prediction into an
                ignored keypoint of B is an FP

``standard-position`` (``standard`` with duplicates counted by position)
    as ``standard``, but keypoints of one image that share a position (SIFT's second
    orientation at 14-19 % of its top-512 positions) count as one place: a match is correct on
    any row at the GT partner's position, and a group pair holds min(|A|, |B|) positives
    (:func:`jaxglue.metrics.match_counts_by_position`). Its F1 does not depend on the rows'
    order, which ``standard``'s does by up to 6 points (docs/evaluation.md)

All share the pairs' selection rules, the GT pose (refined or not) and the 3 / 5 px
thresholds.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxglue.metrics import IGNORE_RULES, MatchCounts, match_counts, match_counts_by_position

DUPLICATE_RULES = ("row", "position")


@dataclasses.dataclass(frozen=True)
class Protocol:
    """One evaluation protocol (see the module docstring)."""

    name: str
    nms_radius: float           # px; 0 = the detector's raw top-N
    fill_random: bool           # pad to exactly N keypoints with random points
    depth_tolerance: float      # relative depth agreement of the occlusion test
    occluded_unmatched: bool    # occluded keypoints UNMATCHED (True) or, near a keypoint, IGNOREd
    ignore_rule: str            # metrics.IGNORE_RULES: "either" or "a_only"
    summary: str = ""
    # "row": the labels' rows decide; "position": rows at one position count as one place
    duplicates: str = "row"

    def __post_init__(self):
        if self.ignore_rule not in IGNORE_RULES:
            raise ValueError(f"Protocol.ignore_rule: expected one of {IGNORE_RULES}, got {self.ignore_rule!r}")
        if self.duplicates not in DUPLICATE_RULES:
            raise ValueError(f"Protocol.duplicates: expected one of {DUPLICATE_RULES}, got {self.duplicates!r}")

    def data_overrides(self) -> dict:
        """The DataConfig fields this protocol fixes (keypoints and label rules)."""
        return {"nms_radius": float(self.nms_radius), "fill_random": self.fill_random,
                "depth_tolerance": float(self.depth_tolerance), "occluded_unmatched": self.occluded_unmatched}

    def counts(self, pred_matches0: np.ndarray, gt_matches0: np.ndarray, gt_matches1: np.ndarray | None,
               kpts0: np.ndarray | None = None, kpts1: np.ndarray | None = None) -> MatchCounts:
        """TP / FP / FN of predicted matches [N_A] under this protocol's ignore rule (and, for
        ``duplicates="position"``, the keypoints kpts0 [N_A, 2] / kpts1 [N_B, 2] the labels
        were made for)."""
        if self.duplicates == "row":
            return match_counts(pred_matches0, gt_matches0, gt_matches1=gt_matches1, ignore=self.ignore_rule)
        if kpts0 is None or kpts1 is None:
            raise ValueError(f"kpts0, kpts1: protocol {self.name} counts by position and needs both images' keypoints")
        return match_counts_by_position(pred_matches0, gt_matches0, kpts0, kpts1, gt_matches1, self.ignore_rule)

    def describe(self) -> str:
        """One line for a table's notes."""
        kp = "raw top-N, no NMS, no fill-in" if self.nms_radius == 0 and not self.fill_random else (
            f"NMS {self.nms_radius:g} px" + (", random fill-in to N" if self.fill_random else ", no fill-in"))
        occ = "occluded = unmatched" if self.occluded_unmatched else "occluded near a keypoint = ignored"
        ign = "either side's" if self.ignore_rule == "either" else "A's"
        dup = "; keypoints at one position count as one" if self.duplicates == "position" else ""
        return (f"protocol {self.name}: keypoints {kp}; labels 3 px mutual / 5 px unmatched, occlusion at "
                f"{100 * self.depth_tolerance:g} % depth, {occ}; a wrong match into {ign} ignored keypoint is not an FP"
                f"{dup}")


STANDARD = Protocol("standard", nms_radius=0.0, fill_random=False, depth_tolerance=0.10, occluded_unmatched=False,
                    ignore_rule="either", summary="detector's raw top-N; either-side ignore rule")
PROJECT = Protocol("project", nms_radius=4.0, fill_random=True, depth_tolerance=0.05, occluded_unmatched=True,
                   ignore_rule="a_only", summary="training's keypoints (NMS 4 px, fill-in); A-only ignore rule")
STANDARD_POSITION = dataclasses.replace(STANDARD, name="standard-position", duplicates="position",
                                        summary="standard, keypoints at one position counted as one")
PROTOCOLS = {p.name: p for p in (STANDARD, PROJECT, STANDARD_POSITION)}


def get_protocol(name: str | Protocol) -> Protocol:
    """A Protocol by name ("standard" | "project" | "standard-position"); ValueError naming
    --protocol otherwise."""
    if isinstance(name, Protocol):
        return name
    if name not in PROTOCOLS:
        raise ValueError(f"--protocol: expected one of {', '.join(PROTOCOLS)}, got {name!r}")
    return PROTOCOLS[name]
