"""jaxglue.track: trajectories and their metrics (against evo), motion models, and the tracker
on a generated sequence with a known trajectory, a blank frame, an IMU gap and real TUM frames."""

from __future__ import annotations

import dataclasses
import shutil

import cv2
import numpy as np
import pytest

from jaxglue.data import read_eth3d
from jaxglue.data import synthetic as S
from jaxglue.data.tum_format import read_tum as read_tum_dataset
from jaxglue.track import (ConstantVelocity, ImuIncrement, ImuModel, TrackerConfig, align_rigid, ate_rmse, make_matcher,
                           read_tum, rpe_rmse, track, trajectory_errors, write_tum)
from jaxglue.track.__main__ import main as track_main
from jaxglue.track.trajectory import evo_available, evo_errors, rotmat_to_quat_xyzw


def _random_poses(rng, n, step_deg=2.0, step_m=0.03):
    """A smooth random camera-to-world trajectory [n, 4, 4]."""
    poses = [np.eye(4)]
    for _ in range(n - 1):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.deg2rad(step_deg) * rng.normal(size=(3, 1)))[0]
        T[:3, 3] = step_m * rng.normal(size=3)
        poses.append(poses[-1] @ T)
    return np.stack(poses)


def _noisy(rng, poses, deg=0.5, m=0.01):
    out = []
    for P in poses:
        E = np.eye(4)
        E[:3, :3] = cv2.Rodrigues(np.deg2rad(deg) * rng.normal(size=(3, 1)))[0]
        E[:3, 3] = m * rng.normal(size=3)
        out.append(P @ E)
    return np.stack(out)


def test_quaternion_and_tum_file_roundtrip(tmp_path, rng):
    poses = _random_poses(rng, 40, step_deg=40)      # large rotations: every Shepperd branch
    t = 1e9 + np.arange(40) / 30.0
    for P in poses:
        q = rotmat_to_quat_xyzw(P[:3, :3])
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    t2, p2 = read_tum(write_tum(tmp_path / "traj.txt", t, poses))
    np.testing.assert_allclose(t2, t, atol=2e-6)
    np.testing.assert_allclose(p2, poses, atol=1e-7)


def test_alignment_recovers_a_known_rigid_transform(rng):
    gt = _random_poses(rng, 50)
    S_true = np.eye(4)
    S_true[:3, :3] = cv2.Rodrigues(np.array([[0.3], [-1.0], [2.0]]))[0]
    S_true[:3, 3] = [1.0, -2.0, 0.5]
    est = np.linalg.inv(S_true) @ gt                  # the same trajectory in another world frame
    np.testing.assert_allclose(align_rigid(est[:, :3, 3], gt[:, :3, 3]), S_true, atol=1e-9)
    assert ate_rmse(est, gt) < 1e-9
    rt, rr = rpe_rmse(est, gt, 5)                      # relative motions do not see the world frame
    assert rt < 1e-9 and rr < 1e-5


def test_rpe_of_a_constant_per_frame_error_is_analytic(rng):
    gt = _random_poses(rng, 30)
    E = np.eye(4)
    E[:3, 3] = [0.01, 0.0, 0.0]                        # every step 1 cm too far along the camera's x
    est = [gt[0]]
    for i in range(1, 30):
        est.append(est[-1] @ (np.linalg.inv(gt[i - 1]) @ gt[i]) @ E)
    rt, rr = rpe_rmse(np.stack(est), gt, 1)
    assert abs(rt - 0.01) < 1e-9 and rr < 1e-5


@pytest.mark.skipif(not evo_available(), reason="evo is not installed (pip install 'jaxglue[track]')")
def test_own_ate_and_rpe_agree_with_evo(rng):
    gt = _random_poses(rng, 120)
    t = np.arange(120) / 10.0
    est = _noisy(rng, gt)
    S_ = np.eye(4)
    S_[:3, :3] = cv2.Rodrigues(np.array([[0.2], [0.1], [-0.4]]))[0]
    S_[:3, 3] = [0.3, 0.1, -0.2]
    est = S_ @ est                                      # an unaligned estimate
    ours, theirs = trajectory_errors(t, est, gt), evo_errors(t, est, gt)
    assert ours.delta_frames == theirs.delta_frames == 10
    assert ours.ate_m > 0.005
    np.testing.assert_allclose([ours.ate_m, ours.rpe_m, ours.rpe_deg], [theirs.ate_m, theirs.rpe_m, theirs.rpe_deg],
                               rtol=1e-6)


def test_constant_velocity_repeats_the_last_motion(rng):
    poses = _random_poses(rng, 2, step_deg=5, step_m=0.1)
    step = np.linalg.inv(poses[0]) @ poses[1]
    pred = ConstantVelocity().predict(list(poses), [0.0, 0.1], 0.2, 1, 2)
    np.testing.assert_allclose(pred, poses[1] @ step, atol=1e-12)
    half = ConstantVelocity().predict(list(poses), [0.0, 0.1], 0.15, 1, 2)   # half the time step
    rel = np.linalg.inv(poses[1]) @ half            # rotation by half the angle, half the translation
    np.testing.assert_allclose(cv2.Rodrigues(np.ascontiguousarray(rel[:3, :3]))[0],
                               0.5 * cv2.Rodrigues(np.ascontiguousarray(step[:3, :3]))[0], atol=1e-12)
    np.testing.assert_allclose(rel[:3, 3], 0.5 * step[:3, 3], atol=1e-12)


@pytest.fixture(scope="module")
def syn_dir(tmp_path_factory):
    # 1 s of the synthetic world at 30 Hz, ideal images: the trajectory is known exactly
    cfg = S.SyntheticConfig(sequences=1, duration_s=1.0, imu_noise=None, photometric=None, seed=3)
    return S.generate(tmp_path_factory.mktemp("track-syn"), cfg)[0]


@pytest.fixture(scope="module")
def syn(syn_dir):
    return read_eth3d(syn_dir)[0]


def test_imu_increment_is_gt_without_error_and_biased_by_the_stated_gyro_bias(syn):
    exact = ImuIncrement(syn, ImuModel(gyro_noise_density=0, accel_noise_density=0, gyro_bias_dps=0,
                                       velocity_error_mps=0))
    P = [f.pose for f in syn.frames]
    t = [f.timestamp for f in syn.frames]
    pred = exact.predict([P[4]], [t[4]], t[7], 4, 7)
    np.testing.assert_allclose(pred, P[7], atol=1e-9)
    biased = ImuIncrement(syn, ImuModel(gyro_noise_density=0, accel_noise_density=0, gyro_bias_dps=3.0,
                                        velocity_error_mps=0.05))
    pred = biased.predict([P[4]], [t[4]], t[7], 4, 7)
    E = np.linalg.inv(P[7]) @ pred
    dt = t[7] - t[4]
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(np.ascontiguousarray(E[:3, :3]))[0]))
    assert abs(angle - 3.0 * dt) < 1e-6                              # bias x time
    assert abs(np.linalg.norm(E[:3, 3]) - 0.05 * dt) < 1e-3 * dt      # velocity error x time
    # the white-noise part is drawn from the preintegration covariance: it grows with the interval
    noisy = ImuIncrement(syn, ImuModel())
    c1, c2 = noisy.increment_covariance(t[0], t[3]), noisy.increment_covariance(t[0], t[15])
    assert np.all(np.diag(c2)[:3] > np.diag(c1)[:3]) and np.all(np.diag(c1) >= 0)


def test_keyframe_pose_covariance_agrees_with_monte_carlo(rng):
    """The increment's [phi, p] error carried to T_AB = N^-1 T_PA, against sampled poses."""
    from jaxglue.track import keyframe_pose_covariance

    N, T_PA = _random_poses(rng, 2, step_deg=8.0, step_m=0.2)[1], _random_poses(rng, 2, step_deg=8.0, step_m=0.3)[1]
    T_AB = np.linalg.inv(N) @ T_PA
    L = rng.normal(size=(6, 6)) * np.r_[[np.radians(0.5)] * 3, [0.01] * 3][:, None]
    C = L @ L.T
    pred = keyframe_pose_covariance(N, T_AB, C)
    e = rng.multivariate_normal(np.zeros(6), C, size=20000)
    d = np.empty_like(e)
    for i, (phi, p) in enumerate(zip(e[:, :3], e[:, 3:])):
        Np = np.eye(4)
        Np[:3, :3], Np[:3, 3] = N[:3, :3] @ cv2.Rodrigues(phi.reshape(3, 1))[0], N[:3, 3] + p
        Tp = np.linalg.inv(Np) @ T_PA
        d[i, :3] = cv2.Rodrigues(np.ascontiguousarray(Tp[:3, :3] @ T_AB[:3, :3].T))[0].ravel()   # Exp(dtheta) R
        d[i, 3:] = Tp[:3, 3] - T_AB[:3, 3]
    np.testing.assert_allclose(np.cov(d.T), pred, atol=0.05 * np.abs(pred).max())
    np.testing.assert_allclose(pred, pred.T)


def test_imu_motion_states_a_covariance_that_the_prior_carries(syn):
    import jaxglue

    P = [f.pose for f in syn.frames]
    t = [f.timestamp for f in syn.frames]
    imu_motion = ImuIncrement(syn, ImuModel())
    _, C = imu_motion.predict_with_covariance([P[4]], [t[4]], t[7], 4, 7)
    dt = t[7] - t[4]
    assert C.shape == (6, 6) and np.all(np.linalg.eigvalsh(C) > 0)
    assert np.diag(C)[0] >= (np.radians(ImuModel.gyro_bias_dps) * dt) ** 2 / 3   # bias share at least
    assert ConstantVelocity().predict_with_covariance([P[4]], [t[4]], t[7], 4, 7)[1] is None
    params = jaxglue.load("pretrained")
    seen = []

    def spy(fa, fb, prior, size):
        seen.append(prior)
        return make_matcher("jaxglue", params)(fa, fb, prior, size)

    spy.uses_prior = True
    res = track(syn, spy, TrackerConfig(step=3, prior_covariance=True))
    assert res.losses == 0 and ate_rmse(res.poses, res.gt) < 0.02
    assert all(p is not None and p.metric_AB is not None for p in seen)


def test_tracker_recovers_the_generated_trajectory(syn):
    res = track(syn, make_matcher("mnn"), TrackerConfig(step=2))
    assert res.losses == 0 and len(res.t) == 15
    assert ate_rmse(res.poses, res.gt) < 0.01                        # metres, over 1 s of motion
    rt, rr = rpe_rmse(res.poses, res.gt, 3)
    assert rt < 0.01 and rr < 0.5
    assert min(r.inliers for r in res.records[1:]) >= 50
    assert all(r.keyframe >= 0 for r in res.records[1:])


@pytest.mark.slow  # ~30 s (the shipped model over a synthetic sequence); python -m pytest -m slow
def test_tracker_with_the_shipped_model_and_its_prior(syn):
    import jaxglue

    params = jaxglue.load("pretrained")
    res = track(syn, make_matcher("jaxglue", params), TrackerConfig(step=3))
    assert res.losses == 0 and ate_rmse(res.poses, res.gt) < 0.02
    assert all(r.with_prior for r in res.records[1:])
    none = track(syn, make_matcher("jaxglue-noprior", params), TrackerConfig(step=3))
    assert not any(r.with_prior for r in none.records[1:])
    # without any motion prior, two passes (geometry from the first) keep the track as well
    two = track(syn, make_matcher("jaxglue-2pass", params), TrackerConfig(step=3))
    assert not any(r.with_prior for r in two.records[1:])
    assert two.losses == 0 and ate_rmse(two.poses, two.gt) < 0.02
    # an IMU gap: the jaxglue matcher falls back to two passes and does not lose the frames
    gaps = {6, 9}
    gapped = track(syn, make_matcher("jaxglue", params), TrackerConfig(step=3), imu_gaps=gaps)
    by_frame = {r.frame: r for r in gapped.records}
    assert all(not by_frame[k].with_prior and not by_frame[k].lost for k in gaps)
    assert gapped.losses == 0 and ate_rmse(gapped.poses, gapped.gt) < 0.02


def test_gate_matches0_drops_a_match_far_outside_the_stated_covariance():
    """A prior stating 2 px per axis: matches at 1 px pass the 99 % gate, one at 20 px does not,
    keyframe rows without a prediction are never gated."""
    from jaxglue.prior import prior_from_homography
    from jaxglue.track.odometry import gate_matches0
    from jaxglue.uncertainty import covariance_metric

    kA = np.array([[100.0, 100], [200, 150], [300, 300], [400, 200]])
    kB = kA + np.array([[1.0, 0], [0, -1], [20, 0], [0, 1]])          # the third lies 20 px off
    pr = prior_from_homography(kA, kB, np.eye(3), (480, 640), (480, 640)).numpy()
    met = np.asarray(covariance_metric(np.tile(4.0 * np.eye(2, dtype=np.float32), (4, 1, 1)), (480, 640)))
    pr = pr._replace(metric_AB=met, metric_BA=met)
    m0 = np.array([0, 1, 2, 3])
    np.testing.assert_array_equal(gate_matches0(pr, m0, 9.21), [0, 1, -1, 3])
    np.testing.assert_array_equal(gate_matches0(pr, m0, 0.0), m0)                    # off
    np.testing.assert_array_equal(gate_matches0(pr, np.array([0, -1, -1, 3]), 9.21), [0, -1, -1, 3])
    blind = pr._replace(valid_A=np.array([True, True, False, True]), valid_B=np.array([True, True, False, True]))
    np.testing.assert_array_equal(gate_matches0(blind, m0, 9.21), m0)               # no prediction: kept
    with pytest.raises(ValueError, match="TrackerConfig.prior_gate"):
        TrackerConfig(prior_gate=-1.0)


@pytest.mark.slow  # ~40 s (a shipped model over a synthetic sequence, twice)
def test_tracker_prior_gate_falls_back_to_every_match_when_the_gate_loses_the_frame(syn):
    import jaxglue

    params = jaxglue.load("sift-fast-syn")
    cfg = TrackerConfig(step=3, prior_covariance=True, prior_gate=9.21)
    res = track(syn, make_matcher("jaxglue", params), cfg)
    assert res.losses == 0 and ate_rmse(res.poses, res.gt) < 0.02
    # a gate no match passes: every frame falls back to the ungated matches, says so, and is not lost
    tight = track(syn, make_matcher("jaxglue", params), dataclasses.replace(cfg, prior_gate=1e-9))
    assert tight.losses == 0 and ate_rmse(tight.poses, tight.gt) < 0.02
    assert all("the gated matches left the frame lost" in r.note for r in tight.records[1:])


def test_a_blank_frame_is_lost_and_an_imu_gap_is_survived(syn_dir, tmp_path):
    d = tmp_path / "seq"
    shutil.copytree(syn_dir, d)
    seq = read_eth3d(d)[0]
    blank = 12
    img = cv2.imread(str(seq.frames[blank].image))
    cv2.imwrite(str(seq.frames[blank].image), np.zeros_like(img))
    gaps = {8, 9, 10}
    res = track(seq, make_matcher("guided15"), TrackerConfig(step=2), imu_gaps=gaps)
    by_frame = {r.frame: r for r in res.records}
    assert by_frame[blank].lost and "no keypoints" in by_frame[blank].note
    assert not by_frame[blank].new_keyframe                          # nothing to re-initialise from
    # guided search has nothing to search around in the gap: lost, but it says so and goes on
    assert all(not by_frame[k].with_prior for k in (8, 10))
    assert all(by_frame[k].lost for k in (8, 10))
    later = [r for r in res.records if r.frame > blank]
    assert later and not any(r.lost for r in later)
    assert np.all(np.isfinite(res.poses))
    # a descriptor matcher does not need the prior: the gap costs it nothing
    res = track(seq, make_matcher("mnn"), TrackerConfig(step=2), imu_gaps=gaps)
    assert [r.frame for r in res.records if r.lost] == [blank]


def test_fixed_shape_compiles_once_before_the_first_frame(syn_dir, tmp_path):
    """A frame whose keypoints fall into a smaller bucket (most of it dark) used to compile the
    matcher mid-sequence (seconds: a SLAM front end stalls). With the fixed shape (default) the
    one shape compiles in the warm-up, before the first frame."""
    import jaxglue
    from jaxglue import api
    from jaxglue.padding import bucket_size

    d = tmp_path / "seq"
    shutil.copytree(syn_dir, d)
    seq = read_eth3d(d)[0]
    dark = 6
    img = cv2.imread(str(seq.frames[dark].image))
    img[:, : img.shape[1] * 19 // 20] = 0     # a 32-px strip left: ~50 keypoints, bucket 64
    cv2.imwrite(str(seq.frames[dark].image), img)
    # the others: bucket 128; the prior gate (its own compiled function) at the same one shape
    cfg = TrackerConfig(step=3, keypoints=128, min_inliers=4, keyframe_min_inliers=4, prior_gate=9.21)
    params = jaxglue.init(jaxglue.MatcherConfig(descriptor_dim=128, model_dim=32, layers=1, sinkhorn_iterations=7,
                                                match_threshold=0.01), 5)   # a config no other test compiles
    from jaxglue.track import odometry
    before, before_gate = api._match_padded._cache_size(), odometry._gate_compiled._cache_size()
    fixed = track(seq, make_matcher("jaxglue", params), cfg)
    assert api._match_padded._cache_size() == before + 1 and fixed.warmup_s > 0
    assert odometry._gate_compiled._cache_size() <= before_gate + 1   # 0 when another test compiled the shape
    assert len({bucket_size(r.keypoints) for r in fixed.records}) >= 2, [r.keypoints for r in fixed.records]
    assert sum(r.matches for r in fixed.records) > 0
    # the padded calls' matches are the bucketed ones' (test_match_api's pad_to test); the
    # bucketed run itself (two more compiles) is in the slow suite


def test_cli_writes_a_run_folder_and_refuses_a_foreign_one(syn_dir, tmp_path, capsys):
    out = tmp_path / "run"
    rc = track_main(["--dataset", "eth3d", "--data-root", str(syn_dir), "--step", "3", "--matchers", "mnn,guided7",
                     "--out", str(out), "--no-progress"])
    assert rc == 0
    for f in ("config.json", "groundtruth.txt", "summary.json", "summary.md", "trajectories.png", "inliers.png",
              "mnn/trajectory.txt", "mnn/frames.csv", "guided7/worst.png"):
        assert (out / f).is_file(), f
    t_est, p_est = read_tum(out / "mnn" / "trajectory.txt")
    t_gt, p_gt = read_tum(out / "groundtruth.txt")
    assert len(t_est) == len(t_gt) == 10 and ate_rmse(p_est, p_gt) < 0.01
    assert "| mnn |" in capsys.readouterr().out
    # again into its own folder: fine; into a folder that is not a run folder: refused, untouched
    assert track_main(["--dataset", "eth3d", "--data-root", str(syn_dir), "--step", "5", "--matchers", "mnn",
                       "--out", str(out), "--no-progress"]) == 0
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    assert track_main(["--dataset", "eth3d", "--data-root", str(syn_dir), "--matchers", "mnn", "--out", str(foreign),
                       "--no-progress"]) == 2
    assert "refusing" in capsys.readouterr().err
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    assert track_main(["--dataset", "eth3d", "--data-root", str(syn_dir), "--matchers", "sift-nn",
                       "--out", str(tmp_path / "x")]) == 2
    assert track_main(["--dataset", "eth3d", "--data-root", str(syn_dir), "--frames", "20:10",
                       "--out", str(tmp_path / "y")]) == 2
    capsys.readouterr()
    assert track_main(["--dataset", "eth3d", "--data-root", str(syn_dir), "--matchers", "jaxglue", "--prior-gate", "-1",
                       "--out", str(tmp_path / "z"), "--no-progress"]) == 2
    assert "TrackerConfig.prior_gate" in capsys.readouterr().err
    assert track_main(["--dataset", "eth3d", "--data-root", str(syn_dir), "--matchers", "mnn", "--sift-contrast", "0",
                       "--out", str(tmp_path / "c"), "--no-progress"]) == 2
    assert "contrast_threshold" in capsys.readouterr().err


def test_tracker_on_real_tum_frames(shared_data):
    seq = read_tum_dataset(shared_data / "tum_fr1_rpy")[0]
    res = track(seq, make_matcher("mnn"), TrackerConfig(step=3))
    assert res.losses == 0
    assert ate_rmse(res.poses, res.gt) < 0.03        # measured 0.013 m over these 3 s


@pytest.mark.skipif(not evo_available(), reason="evo is not installed (pip install 'jaxglue[track]')")
def test_evo_accepts_slightly_non_orthogonal_rotations(rng):
    """GT rotations built from float32 quaternions are orthonormal to ~1e-7 only, and a chain of compositions drifts further; evo refuses
    such matrices, so they are projected onto SO(3) first."""
    gt = _random_poses(rng, 40)
    gt[:, :3, :3] += 2e-6 * rng.normal(size=(40, 3, 3))   # evo refuses > 1e-6
    e = evo_errors(np.arange(40) / 10.0, _noisy(rng, gt), gt)
    assert np.isfinite([e.ate_m, e.rpe_m, e.rpe_deg]).all()



def _pose_scene(rng, n_in, n_out):
    """M = n_in + n_out matches between a keyframe and a new 640x480 camera: keyframe points
    X_kf [M, 3], new-camera points X_new [M, 3], pixels uv_kf / uv_new [M, 2], the true motion
    T [4, 4]; the first n_in matches exact, the rest with a random new-frame pixel (outliers)."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    M = n_in + n_out
    X_kf = np.column_stack([rng.uniform(-1.5, 1.5, M), rng.uniform(-1, 1, M), rng.uniform(1.5, 4, M)])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
    T[:3, 3] = [0.05, -0.02, 0.03]
    X_new = X_kf @ T[:3, :3].T + T[:3, 3]
    uv_kf = X_kf[:, :2] / X_kf[:, 2:] * 500.0 + [320, 240]
    uv_new = X_new[:, :2] / X_new[:, 2:] * 500.0 + [320, 240]
    uv_new[n_in:] = rng.uniform([0, 0], [640, 480], (n_out, 2))
    X_new[n_in:] = np.nan                     # an outlier's new pixel has no depth of its own
    return X_kf, X_new, uv_kf, uv_new, K, T


def _perturbed(T, deg, m, rng):
    D = np.eye(4)
    axis = rng.normal(size=3)
    D[:3, :3] = cv2.Rodrigues(np.radians(deg) * axis / np.linalg.norm(axis))[0]
    D[:3, 3] = m * rng.normal(size=3) / np.sqrt(3)
    return D @ T


def _angle_deg(R):
    return np.degrees(np.linalg.norm(cv2.Rodrigues(np.ascontiguousarray(R))[0]))


def test_pose_keeps_the_motion_prediction_when_ransac_cannot_find_it(rng):
    from jaxglue.track.pose import PoseConfig, estimate_pose

    # 20 inliers among 220 matches (9 %): 50 random samples of RANSAC almost never hold only
    # inliers; a prediction 0.2 deg / 5 mm off lies within 3 px of most of them
    X_kf, X_new, uv_kf, uv_new, K, T = _pose_scene(rng, 20, 200)
    X_new[:] = np.nan
    guess = _perturbed(T, 0.2, 0.005, rng)
    cfg = PoseConfig(ransac_iterations=50)
    T_est, inl, won = estimate_pose(X_kf, X_new, uv_kf, uv_new, K, guess, cfg)
    assert won == "prediction" and inl[:20].all() and inl.sum() < 30
    err = np.linalg.inv(T) @ T_est
    assert _angle_deg(err[:3, :3]) < 0.05 and np.linalg.norm(err[:3, 3]) < 0.003
    _, inl_r, won = estimate_pose(X_kf, X_new, uv_kf, uv_new, K, guess,
                                  dataclasses.replace(cfg, prediction_hypothesis=False))
    assert won != "prediction" and inl_r.sum() < inl.sum()


def test_pose_prefers_ransac_over_a_wrong_prediction(rng):
    from jaxglue.track.pose import estimate_pose

    X_kf, X_new, uv_kf, uv_new, K, T = _pose_scene(rng, 150, 50)
    guess = _perturbed(T, 15.0, 0.3, rng)                       # far off: no px-level inliers
    T_est, inl, won = estimate_pose(X_kf, X_new, uv_kf, uv_new, K, guess)
    assert won in ("forward", "reverse") and inl[:150].all() and inl[150:].sum() <= 2
    np.testing.assert_allclose(T_est, T, atol=1e-6)


def test_two_sided_pose_uses_matches_with_new_frame_depth_only(rng):
    from jaxglue.track.pose import PoseConfig, estimate_pose

    # 60 inliers: 20 with depth in the keyframe only, 40 in the new frame only; 20 outliers
    X_kf, X_new, uv_kf, uv_new, K, T = _pose_scene(rng, 60, 20)
    X_kf[20:60] = np.nan
    X_new[:20] = np.nan
    guess = _perturbed(T, 3.0, 0.05, rng)                        # too far for the prediction to win
    T_est, inl, won = estimate_pose(X_kf, X_new, uv_kf, uv_new, K, guess)
    # (the forward RANSAC, polished on both directions, may reach the same pose first)
    assert won in ("forward", "reverse") and inl[:60].all() and inl[60:].sum() <= 2
    np.testing.assert_allclose(T_est, T, atol=1e-6)
    _, inl1, won1 = estimate_pose(X_kf, X_new, uv_kf, uv_new, K, guess, PoseConfig(two_sided=False))
    assert won1 == "forward" and not inl1[20:60].any() and inl1[:20].all()


def test_refine_pose_reaches_the_true_motion_from_both_directions(rng):
    from jaxglue.track.pose import inlier_masks, refine_pose

    X_kf, X_new, uv_kf, uv_new, K, T = _pose_scene(rng, 40, 0)
    start = _perturbed(T, 1.0, 0.02, rng)
    # forward pairs alone, reverse pairs alone, and both: each pins the 6-dof motion
    for f, b in ((slice(0, 40), slice(0, 0)), (slice(0, 0), slice(0, 40)), (slice(0, 20), slice(20, 40))):
        T_est = refine_pose(start, X_kf[f], uv_new[f], X_new[b], uv_kf[b], K)
        np.testing.assert_allclose(T_est, T, atol=1e-7)
    fwd, rev = inlier_masks(T, X_kf, X_new, uv_kf, uv_new, K, 1e-6)
    assert fwd.all() and rev.all()


def test_pose_jacobian_agrees_with_central_differences(rng):
    from jaxglue.track.pose import _residuals, _se3_update, pose_jacobian

    X_kf, X_new, uv_kf, uv_new, K, T = _pose_scene(rng, 12, 0)
    T0 = _perturbed(T, 2.0, 0.05, rng)
    f, b = slice(0, 7), slice(5, 12)
    J = pose_jacobian(T0, X_kf[f], X_new[b], K)
    num = np.empty_like(J)
    for j in range(6):
        d = np.zeros(6)
        d[j] = 1e-6
        num[:, j] = (_residuals(_se3_update(d, T0), X_kf[f], uv_new[f], X_new[b], uv_kf[b], K)
                     - _residuals(_se3_update(-d, T0), X_kf[f], uv_new[f], X_new[b], uv_kf[b], K)) / 2e-6
    np.testing.assert_allclose(J, num, rtol=1e-4, atol=1e-3)


def test_a_settled_inlier_set_is_polished_once_and_gives_what_its_own_lm_gives(rng):
    from jaxglue.track.pose import PoseConfig, _polish

    # noisy inliers, so the LM minimum is not the true motion and each start must find it
    X_kf, X_new, uv_kf, uv_new, K, T = _pose_scene(rng, 120, 40)
    uv_new[:120] += rng.normal(0, 0.7, (120, 2))
    uv_kf[:120] += rng.normal(0, 0.7, (120, 2))
    cfg = PoseConfig()
    starts = [_perturbed(T, 0.3, 0.006, rng) for _ in range(3)]
    alone = [_polish(S, X_kf, X_new, uv_kf, uv_new, K, cfg) for S in starts]
    settled: dict = {}
    shared = [_polish(S, X_kf, X_new, uv_kf, uv_new, K, cfg, settled=settled) for S in starts]
    assert len(settled) == 1                                   # one inlier set, polished once
    for (Ta, fa, ra), (Ts, fs, rs) in zip(alone, shared):
        assert np.array_equal(fa, fs) and np.array_equal(ra, rs) and fa[:120].sum() > 100
        np.testing.assert_allclose(Ts, Ta, atol=1e-8)         # the same minimum from every start
    assert not np.allclose(alone[0][0], T, atol=1e-6)         # (the noise moved it off the truth)


def test_the_imu_gate_rejects_a_self_consistent_wrong_pose(rng):
    from jaxglue.track.pose import deviation, estimate_pose

    # 40 matches follow the true motion, 80 a motion 15 deg / 0.3 m away (a repeated structure
    # matched wholesale): the most inliers point to the wrong pose unless the IMU rules it out
    X_kf, X_new, uv_kf, uv_new, K, T = _pose_scene(rng, 120, 0)
    wrong = _perturbed(T, 15.0, 0.3, rng)
    Xw = X_kf[40:] @ wrong[:3, :3].T + wrong[:3, 3]
    keep = Xw[:, 2] > 0.2
    X_kf, X_new, uv_kf, uv_new = (a[np.r_[np.arange(40), 40 + np.flatnonzero(keep)]] for a in (X_kf, X_new, uv_kf, uv_new))
    Xw = Xw[keep]
    uv_new[40:] = Xw[:, :2] / Xw[:, 2:] * 500.0 + [320, 240]
    X_new[40:] = np.nan
    assert keep.sum() > 50
    guess = _perturbed(T, 0.5, 0.01, rng)
    T_free, _, _ = estimate_pose(X_kf, X_new, uv_kf, uv_new, K, guess)
    assert deviation(T_free, T)[0] > 10                          # without the gate: the wrong pose
    T_g, inl, won = estimate_pose(X_kf, X_new, uv_kf, uv_new, K, guess, gate=True)
    assert deviation(T_g, T)[0] < 0.01 and inl[:40].all() and inl[40:].sum() <= 2
    # nothing near the prediction: the frame is lost and says why
    T_none, _, won = estimate_pose(X_kf[40:], X_new[40:], uv_kf[40:], uv_new[40:], K, guess, gate=True)
    assert T_none is None and won == "gated"
