"""Does F1 depend on the row order of keypoints that share a position?

SIFT repeats a position with a second orientation (same response) for 14-19 % of its top-512.
``jaxglue.features.extract`` describes every detection and keeps the N strongest by a stable
sort, so such duplicates stay in detection order; ``cv2.SIFT_create(N)`` (what the independent
evaluation calls) keeps the N strongest by a partial sort first, which puts them in another
order. The features are the same set; the matchers are permutation-equivariant; only the
position-based labels (mutual nearest within 3 px) can differ. This scores one model and mutual
NN on the same pairs with both orders, counted by row and by position (keypoints at one
position as one place: the ``standard-position`` protocol's counting):

    python research/duplicate_order.py [--ckpt sift-fast] [--data ../shared/data/tum_fr1_rpy]

Written up in docs/evaluation.md, "The order of duplicate keypoints moves F1".
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

import jaxglue
from jaxglue import geometry as g
from jaxglue import groundtruth as GT
from jaxglue.baselines import mutual_nearest_neighbour
from jaxglue.data import read_tum
from jaxglue.data.motion import gt_relative_pose, pose_with_error
from jaxglue.features import FeatureConfig, Features, extract, nms
from jaxglue.metrics import MatchCounts, match_counts, match_counts_by_position
from jaxglue.uncertainty import pose_covariance_for_error

PAIRS = ((5, 6), (20, 23), (40, 45), (60, 62), (75, 80))   # tests/test_real_data.py's TUM sample pairs


def opencv_order(image: np.ndarray, n: int) -> Features:
    """SIFT top-n as ``cv2.SIFT_create(n)`` returns it, stable-sorted by response (the
    independent evaluation's ``sift_features``), descriptors L2-normalised as ``extract``'s."""
    kps, desc = cv2.SIFT_create(n).detectAndCompute(image, None)
    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    resp = np.array([k.response for k in kps], np.float32)
    keep = nms(pts, resp, 0, n)
    d = desc[keep].astype(np.float32)
    return Features(pts[keep], d / np.linalg.norm(d, axis=1, keepdims=True), resp[keep] / resp.max(),
                    np.zeros(len(keep), bool))


def counts(seq, params, features, by_position: bool = False) -> tuple[MatchCounts, MatchCounts, list[int]]:
    """(model with a 1 deg / 1 cm prior stating its covariance, mutual NN, duplicate positions
    per image B) over PAIRS, labelled as tests/test_real_data.py labels them; `by_position`:
    counted with keypoints at one position as one place (metrics.match_counts_by_position)."""
    model, mnn, dups = MatchCounts(0, 0, 0), MatchCounts(0, 0, 0), []
    rng = np.random.default_rng(0)
    for i, j in PAIRS:
        fa, fb = features(seq.image(i)), features(seq.image(j))
        dups.append(len(fb.kpts) - len(np.unique(fb.kpts, axis=0)))
        da, db = seq.depth(i), seq.depth(j)
        za = np.asarray(g.sample_depth(da, fa.kpts, "nearest")[0])
        m_nn = mutual_nearest_neighbour(fa.desc, fb.desc)
        T = GT.refine_relative_pose(fa.kpts, za, fb.kpts, m_nn, seq.K, seq.K, gt_relative_pose(seq, i, j)).T_01
        gt = GT.gt_from_depth(fa.kpts, fb.kpts, da, db, seq.K, seq.K, T)
        prior = jaxglue.prior_from_depth(fa.kpts, fb.kpts, da, db, seq.K, seq.K, pose_with_error(T, 1.0, 0.01, rng),
                                         pose_cov=pose_covariance_for_error(1.0, 0.01))
        r = jaxglue.match(params, (fa.kpts, fb.kpts), (fa.desc, fb.desc), prior, image_size=seq.image_size)
        if by_position:
            def count(m):
                return match_counts_by_position(m, gt.matches0, fa.kpts, fb.kpts)
        else:
            def count(m):
                return match_counts(m, gt.matches0)
        model, mnn = model + count(r.matches0), mnn + count(m_nn)
    return model, mnn, dups


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="sift-fast")
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/tum_fr1_rpy")
    p.add_argument("--keypoints", type=int, default=512)
    a = p.parse_args()
    seq, params = read_tum(a.data)[0], jaxglue.load(a.ckpt)
    orders = {"extract (detection order among ties)": lambda im: extract(im, FeatureConfig(max_keypoints=a.keypoints, nms_radius=0)),
              "cv2.SIFT_create(N) order": lambda im: opencv_order(im, a.keypoints)}
    for by_position in (False, True):
        print("counted by position (metrics.match_counts_by_position):" if by_position else "counted by row:")
        for name, features in orders.items():
            model, mnn, dups = counts(seq, params, features, by_position)
            print(f"  {name}: model F1 {model.f1:.3f} (TP {model.tp}, FP {model.fp}), mutual NN F1 {mnn.f1:.3f} "
                  f"(TP {mnn.tp}, FP {mnn.fp}); duplicate positions per image {dups}")


if __name__ == "__main__":
    main()
