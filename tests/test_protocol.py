"""Evaluation protocols: the either-side ignore rule, label-free epipolar metrics, occlusion
labels, and the keypoints each protocol hands the matchers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jaxglue.groundtruth import IGNORE, UNMATCHED, gt_from_depth
from jaxglue.groundtruth import _labels
from jaxglue.metrics import (epipolar_correct, homography_correct, match_counts, match_counts_by_position,
                             position_groups, symmetric_epipolar_error)
from jaxglue.protocol import PROJECT, PROTOCOLS, STANDARD, STANDARD_POSITION, get_protocol


def _reference_counts(m0, gt0, gt1, rule):
    """The rules written out pair by pair (as the independent evaluation states them)."""
    tp = fp = 0
    for i, j in enumerate(m0):
        if j < 0:
            continue
        if gt0[i] == j:
            tp += 1
        elif gt0[i] == IGNORE or (rule == "either" and gt1[j] == IGNORE):
            continue
        else:
            fp += 1
    return tp, fp, int(np.sum(np.asarray(gt0) >= 0)) - tp


def test_either_side_rule_on_a_hand_made_pair():
    gt0 = np.array([0, UNMATCHED, IGNORE, 1, 3])
    gt1 = np.array([0, 3, IGNORE, 4, UNMATCHED])
    m0 = np.array([0, 2, 1, 3, 2])
    # i=0 TP; i=1 (unmatched) -> B's 2 is ignored: FP under a_only, dropped under either;
    # i=2 ignored in A: never counted; i=3 -> 3 is wrong (GT 1), B's 3 decided: FP; i=4 -> 2
    # wrong, into an ignored B keypoint: FP under a_only, dropped under either (its GT is an FN)
    assert match_counts(m0, gt0) == (1, 3, 2)
    assert match_counts(m0, gt0, gt_matches1=gt1, ignore="either") == (1, 1, 2)
    assert STANDARD.counts(m0, gt0, gt1) == (1, 1, 2) and PROJECT.counts(m0, gt0, gt1) == (1, 3, 2)


@pytest.mark.parametrize("rule", ["a_only", "either"])
def test_counts_agree_with_the_written_rule_on_random_labels(rule):
    rng = np.random.default_rng(3)
    for _ in range(200):
        n, m = rng.integers(1, 30, 2)
        gt0 = rng.choice([UNMATCHED, IGNORE, 0], n)
        perm = rng.permutation(m)
        pos = np.nonzero(gt0 == 0)[0][:m]
        gt0[gt0 == 0] = UNMATCHED
        gt1 = rng.choice([UNMATCHED, IGNORE], m)
        gt0[pos] = perm[: len(pos)]
        gt1[perm[: len(pos)]] = pos
        m0 = np.where(rng.random(n) < 0.6, rng.integers(0, m, n), -1)
        got = match_counts(m0, gt0, gt_matches1=gt1, ignore=rule)
        assert tuple(got) == _reference_counts(m0, gt0, gt1, rule)


def test_counts_reject_bad_arguments():
    with pytest.raises(ValueError, match="ignore"):
        match_counts(np.zeros(2, int), np.zeros(2, int), ignore="both")
    with pytest.raises(ValueError, match="gt_matches1"):
        match_counts(np.zeros(2, int), np.zeros(2, int), ignore="either")
    with pytest.raises(ValueError, match="out of range"):
        match_counts(np.array([5, -1]), np.zeros(2, int), gt_matches1=np.zeros(3, int), ignore="either")
    with pytest.raises(ValueError, match="--protocol"):
        get_protocol("oracle")
    assert set(PROTOCOLS) == {"standard", "project", "standard-position"} and get_protocol("standard") is STANDARD
    assert "raw top-N" in STANDARD.describe() and "NMS 4 px" in PROJECT.describe()
    assert "one position count as one" in STANDARD_POSITION.describe()
    with pytest.raises(ValueError, match="kpts0, kpts1: protocol standard-position counts by position"):
        STANDARD_POSITION.counts(np.zeros(2, int), np.zeros(2, int), np.zeros(2, int))
    with pytest.raises(ValueError, match="an index beyond kpts1"):
        match_counts_by_position(np.array([5, -1]), np.zeros(2, int), np.zeros((2, 2)), np.zeros((3, 2)))


def test_duplicates_by_position_on_a_hand_made_pair():
    # rows 0 and 1 of each image share a position (two orientations); the labels could pair
    # only one of them (row 0 with row 0), the other rows of the group are IGNOREd
    kpts0 = np.array([[10, 10], [10, 10], [50, 50], [70, 70.0]])
    kpts1 = np.array([[11, 10], [11, 10], [51, 50], [90, 90.0]])
    gt0 = np.array([0, IGNORE, 2, UNMATCHED])
    gt1 = np.array([0, IGNORE, 2, UNMATCHED])
    np.testing.assert_array_equal(position_groups(kpts0), [0, 0, 2, 3])

    def both(m0):
        return (tuple(STANDARD.counts(m0, gt0, gt1)),
                tuple(STANDARD_POSITION.counts(m0, gt0, gt1, kpts0, kpts1)))

    # the orientations crossed against the labels' pairing: by row one TP (row 2) and the
    # group's GT match missed; by position all three places are filled
    assert both(np.array([1, 0, 2, -1])) == ((1, 0, 1), (3, 0, 0))
    # one of the group's two places filled, by the row the labels ignored
    assert both(np.array([-1, 0, 2, -1])) == ((1, 0, 1), (2, 0, 1))
    # a group row sent to another decided keypoint is an FP in both (and by position both of
    # the group's places are missed)
    assert both(np.array([3, -1, 2, -1])) == ((1, 1, 1), (1, 1, 2))
    # the same predictions in the rows' given order are the same counts by row and by position
    assert both(np.array([0, 1, 2, -1]))[1] == (3, 0, 0) and both(np.array([0, -1, 2, -1]))[0] == (2, 0, 0)
    # two rows of a group on one B row: one place, the other prediction an FP
    k1 = np.array([[11, 10], [30, 30], [51, 50], [90, 90.0]])
    assert tuple(match_counts_by_position(np.array([0, 0, 2, -1]), gt0, kpts0, k1)) == (2, 1, 0)


def test_counts_by_position_do_not_depend_on_the_order_of_duplicate_rows():
    """Labels made by position (mutual nearest, as groundtruth makes them) for two orders of the
    same keypoints: counted by row they differ, counted by position they are the same, and
    without duplicates the two countings agree."""
    rng = np.random.default_rng(5)
    changed = 0
    for trial in range(40):
        P = rng.uniform(0, 600, (60, 2)).astype(np.float32)
        # 18 of the 60 points seen twice (another orientation) in three trials of four; the
        # counts are fixed so that the labels compile for two shapes, not one per trial
        dup = np.zeros(60, bool)
        dup[rng.choice(60, 18 if trial % 4 else 0, replace=False)] = True
        missed = set(rng.choice(np.flatnonzero(~dup), 6, replace=False).tolist())
        # rows: (point, orientation); B sees the points shifted by 1 px and misses a few
        rows0 = [(p, o) for p in range(60) for o in range(1 + dup[p])]
        rows1 = [(p, o) for p in range(60) if p not in missed for o in range(1 + dup[p])]
        sides = []
        for order in (np.arange(len(rows1)), rng.permutation(len(rows1))):
            r1 = [rows1[k] for k in order]
            k0 = P[[p for p, _ in rows0]]
            k1 = P[[p for p, _ in r1]] + np.float32(1.0)
            dist = np.linalg.norm(k0[:, None] + 1.0 - k1[None], axis=-1)
            near0, near1 = dist.min(1) < 5, dist.min(0) < 5
            g0, g1 = (np.asarray(x) for x in _labels(dist, near0, near1, np.ones(len(k0), bool),
                                                       np.ones(len(k1), bool), 3.0))
            # an equivariant matcher: the same point and orientation, with a few errors
            where = {row: j for j, row in enumerate(r1)}
            m0 = np.array([where.get(row, -1) for row in rows0])
            wrong = rng.random(len(m0)) < 0.1
            m0[wrong] = -1
            sides.append((m0, g0, g1, k0, k1))
        # the same predictions in both orders (the errors drawn once)
        m0_a, m0_b = sides[0][0], sides[1][0]
        drop = (m0_a < 0) | (m0_b < 0)
        counted = []
        for (m0, g0, g1, k0, k1) in sides:
            m0 = np.where(drop, -1, m0)
            counted.append((tuple(match_counts(m0, g0, gt_matches1=g1, ignore="either")),
                            tuple(match_counts_by_position(m0, g0, k0, k1, g1, "either"))))
        assert counted[0][1] == counted[1][1]
        if not dup.any():
            assert counted[0][0] == counted[0][1] and counted[1][0] == counted[1][1]
        changed += counted[0][0] != counted[1][0]
    assert changed > 0   # the row counts did depend on the order (what this rule removes)


def _two_views(rng, n=200):
    K0 = np.array([[520.0, 0, 320], [0, 515.0, 240], [0, 0, 1]])
    K1 = np.array([[600.0, 0, 330], [0, 598.0, 250], [0, 0, 1]])
    X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 6, n)]
    R, _ = cv2.Rodrigues(np.array([0.05, -0.1, 0.02]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.2, -0.05, 0.03]
    X1 = X @ R.T + T[:3, 3]
    return (X / X[:, 2:]) @ K0.T, (X1 / X1[:, 2:]) @ K1.T, K0, K1, T


def test_epipolar_error_is_zero_on_true_matches_and_matches_opencv_epilines():
    rng = np.random.default_rng(0)
    p0, p1, K0, K1, T = _two_views(rng)
    p0, p1 = p0[:, :2], p1[:, :2]
    assert np.max(symmetric_epipolar_error(p0, p1, K0, K1, T)) < 1e-12
    # wrong partners: compare with point-to-line distances from OpenCV's epilines (K = I)
    q1 = p1[rng.permutation(len(p1))]
    n0 = cv2.undistortPoints(p0.reshape(-1, 1, 2), K0, None).reshape(-1, 2)
    n1 = cv2.undistortPoints(q1.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
    t = T[:3, 3]
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ T[:3, :3]
    l1 = cv2.computeCorrespondEpilines(n0.reshape(-1, 1, 2), 1, E).reshape(-1, 3)   # lines in image 1
    l0 = cv2.computeCorrespondEpilines(n1.reshape(-1, 1, 2), 2, E).reshape(-1, 3)   # lines in image 0
    d1 = np.abs(np.sum(l1[:, :2] * n1, 1) + l1[:, 2])
    d0 = np.abs(np.sum(l0[:, :2] * n0, 1) + l0[:, 2])
    np.testing.assert_allclose(symmetric_epipolar_error(p0, q1, K0, K1, T), d0 ** 2 + d1 ** 2, rtol=1e-5, atol=1e-12)
    # the translation's scale does not matter
    T2 = T.copy()
    T2[:3, 3] *= 7.0
    np.testing.assert_allclose(symmetric_epipolar_error(p0, q1, K0, K1, T2),
                               symmetric_epipolar_error(p0, q1, K0, K1, T), rtol=1e-9, atol=1e-15)


def test_epipolar_correct_counts_true_matches_and_rejects_shuffled_ones():
    rng = np.random.default_rng(1)
    p0, p1, K0, K1, T = _two_views(rng)
    n = len(p0)
    m0 = np.arange(n)
    m0[::4] = -1                      # a quarter unmatched
    wrong = np.arange(1, n, 4)
    m0[wrong] = (wrong + 37) % n      # a quarter matched to another point
    correct, predicted = epipolar_correct(m0, p0[:, :2], p1[:, :2], K0, K1, T)
    assert predicted == n - n // 4
    # every true match is correct; a wrong partner passes only if it lies near the line
    assert n // 2 <= correct <= n // 2 + len(wrong) // 5
    assert epipolar_correct(np.full(n, -1), p0[:, :2], p1[:, :2], K0, K1, T) == (0, 0)


def test_homography_correct_uses_the_gt_homography():
    rng = np.random.default_rng(2)
    H = np.array([[1.1, 0.05, 10], [-0.02, 0.95, -5], [1e-4, 0, 1]])
    p0 = rng.uniform(0, 500, (50, 2))
    w = np.c_[p0, np.ones(50)] @ H.T
    p1 = w[:, :2] / w[:, 2:]
    p1[:10] += 5.0                                  # 10 moved by 7 px
    assert homography_correct(np.arange(50), p0, p1, H) == (40, 50)


def test_occluded_keypoint_is_unmatched_or_ignored_as_the_protocol_says():
    """A keypoint of A whose warp lands on a closer surface in B (occluded) next to a B
    keypoint: UNMATCHED under the training labels, IGNOREd under the standard protocol."""
    K = np.array([[500.0, 0, 100], [0, 500.0, 100], [0, 0, 1]])
    d0 = np.full((200, 200), 4.0, np.float32)
    d1 = np.full((200, 200), 4.0, np.float32)
    d1[80:120, 80:120] = 1.0                        # a near box in B hides A's point at the centre
    k0 = np.array([[100.0, 100.0], [30.0, 30.0]], np.float32)
    k1 = np.array([[102.0, 101.0], [30.5, 30.0]], np.float32)
    T = np.eye(4)
    train = gt_from_depth(k0, k1, d0, d1, K, K, T, max_rel_depth_error=0.05)
    std = gt_from_depth(k0, k1, d0, d1, K, K, T, max_rel_depth_error=0.10, occluded_unmatched=False)
    assert train.matches0[1] == 1 and std.matches0[1] == 1      # the visible point matches either way
    assert train.matches0[0] == UNMATCHED and std.matches0[0] == IGNORE


def test_standard_keypoints_are_the_detectors_raw_top_n(shared_data):
    """nms_radius=0, fill_random=False: exactly OpenCV SIFT's detections, strongest first (as
    the independent evaluation takes them), duplicates with other orientations kept."""
    from jaxglue.data import read_tum
    from jaxglue.features import FeatureConfig, extract

    img = read_tum(shared_data / "tum_fr1_rpy")[0].image(0)
    f = extract(img, FeatureConfig(max_keypoints=512, **{k: v for k, v in STANDARD.data_overrides().items()
                                                          if k in ("nms_radius", "fill_random")}))
    kp, desc = cv2.SIFT_create().detectAndCompute(img, None)
    resp = np.array([k.response for k in kp])
    order = np.argsort(-resp, kind="stable")[:512]
    np.testing.assert_array_equal(f.kpts, np.array([kp[i].pt for i in order], np.float32))
    d = desc[order]
    np.testing.assert_allclose(f.desc, d / np.linalg.norm(d, axis=1, keepdims=True), rtol=1e-6)
    assert not f.random.any()
    dup = len(f.kpts) - len(np.unique(f.kpts, axis=0))
    g = extract(img, FeatureConfig(max_keypoints=512))                     # training's: NMS 4 px
    assert dup > 0 and len(g.kpts) - len(np.unique(g.kpts, axis=0)) == 0
