"""Matching and projection losses on hand-built cases."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxglue import losses as L
from jaxglue.sinkhorn import NEG


def hand_case():
    # 3 keypoints in A, 2 in B (+ dustbins). A0 <-> B1 matched, A1 unmatched, A2 ignored;
    # B0 unmatched.
    P = np.array([[0.1, 0.7, 0.2],
                  [0.2, 0.1, 0.7],
                  [0.3, 0.3, 0.4],
                  [0.4, 0.1, 0.5]])
    gt0 = np.array([1, -1, -2])
    gt1 = np.array([-1, 0])
    return np.log(P)[None], gt0[None], gt1[None], np.ones((1, 3), bool), np.ones((1, 2), bool)


def test_matching_loss_hand_computed():
    log_P, gt0, gt1, m0, m1 = hand_case()
    loss = float(L.matching_loss(log_P, gt0, gt1, m0, m1)[0])
    l_pos = -np.log(0.7)
    l_neg = -(np.log(0.7) + np.log(0.4)) / 2  # A1 -> dustbin column, B0 -> dustbin row
    np.testing.assert_allclose(loss, 2 * l_pos + l_neg, rtol=1e-6)


def test_ignored_and_padded_keypoints_do_not_count():
    log_P, gt0, gt1, m0, m1 = hand_case()
    ref = L.matching_loss(log_P, gt0, gt1, m0, m1)
    lp = log_P.copy()
    lp[0, 2, :] = np.log(1e-9)  # the ignored row
    np.testing.assert_allclose(L.matching_loss(lp, gt0, gt1, m0, m1), ref, rtol=1e-6)
    # pad A with a keypoint labelled unmatched but masked out
    lp = np.concatenate([log_P[:, :3], np.full((1, 1, 3), NEG), log_P[:, 3:]], 1)
    gt0p = np.concatenate([gt0, [[-1]]], 1)
    out = L.matching_loss(lp, gt0p, gt1, np.array([[True, True, True, False]]), m1)
    np.testing.assert_allclose(out, ref, rtol=1e-6)


def test_no_positives_no_negatives_finite():
    log_P = jnp.log(jnp.full((1, 3, 3), 1 / 3))
    none = -2 * jnp.ones((1, 2), jnp.int32)
    loss = L.matching_loss(log_P, none, none, jnp.ones((1, 2), bool), jnp.ones((1, 2), bool))
    assert float(loss[0]) == 0.0
    g = jax.grad(lambda x: L.matching_loss(x, none, none, jnp.ones((1, 2), bool),
                                           jnp.ones((1, 2), bool)).sum())(log_P)
    assert np.isfinite(np.asarray(g)).all()


def test_projection_loss_hand_computed():
    log_P, gt0, gt1, m0, m1 = hand_case()
    # GT reprojection distances (px): A0-B1 = 1 px (mutual minimum), A1-B0 = 12 px (> margin),
    # A2 has no depth (inf)
    dist = np.array([[8.0, 1.0], [12.0, 9.0], [np.inf, np.inf]])[None]
    pos = np.asarray(L.projection_positives(dist, m0, m1, 10.0))[0]
    np.testing.assert_array_equal(pos, [[False, True], [False, False], [False, False]])
    loss = float(L.projection_loss(log_P, dist, gt0, gt1, m0, m1, th=3.0, margin=10.0)[0])
    l_pos = -np.exp(3.0 - 1.0) * np.log(0.7)
    l_neg = -(np.log(0.7) + np.log(0.4)) / 2
    np.testing.assert_allclose(loss, 2 * l_pos + l_neg, rtol=1e-6)
    # a 9 px mutual minimum becomes a (down-weighted) positive
    dist2 = np.array([[12.0, 1.0], [9.5, 20.0], [np.inf, np.inf]])[None]
    pos2 = np.asarray(L.projection_positives(dist2, m0, m1, 10.0))[0]
    assert pos2[1, 0] and pos2[0, 1]
    loss2 = float(L.projection_loss(log_P, dist2, gt0, gt1, m0, m1)[0])
    l_pos2 = -(np.exp(2.0) * np.log(0.7) + np.exp(3 - 9.5) * np.log(0.2)) / 2
    l_neg2 = 0.0  # A1 and B0 are positives now: no negatives left
    np.testing.assert_allclose(loss2, 2 * l_pos2 + l_neg2, rtol=1e-6)


def test_losses_prefer_the_right_assignment():
    gt0, gt1 = np.array([[0, 1, -1]]), np.array([[0, 1]])
    m0, m1 = np.ones((1, 3), bool), np.ones((1, 2), bool)
    good = np.full((4, 3), 0.01)
    good[0, 0] = good[1, 1] = good[2, 2] = 0.95
    uniform = np.full((4, 3), 1 / 3)
    dist = np.array([[0.5, 30.0], [30.0, 0.5], [30.0, 30.0]])[None]
    for fn in (lambda lp: L.matching_loss(lp, gt0, gt1, m0, m1),
               lambda lp: L.projection_loss(lp, dist, gt0, gt1, m0, m1)):
        assert float(fn(np.log(good)[None])[0]) < float(fn(np.log(uniform)[None])[0])


def test_projection_loss_gradients_finite_with_padding_and_inf():
    log_P = jnp.log(jnp.full((1, 4, 3), 0.25)).at[0, 2, :].set(-1e9)  # a padded row holds NEG
    dist = jnp.array([[[1.0, jnp.inf], [jnp.inf, 2.0], [0.5, 0.5]]])
    m0, m1 = jnp.array([[True, True, False]]), jnp.ones((1, 2), bool)
    gt = -jnp.ones((1, 3), jnp.int32)
    g = jax.grad(lambda lp: L.projection_loss(lp, dist, gt, gt[:, :2], m0, m1).sum())(log_P)
    assert np.isfinite(np.asarray(g)).all()
    assert np.all(np.asarray(g)[0, 2] == 0)  # the padded keypoint gets no gradient
