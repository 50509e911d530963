"""``jaxglue.track``: a small keyframe-based RGB-D visual-odometry front end on any matcher.

It is the library's first client that calls it the way a tracker does: every frame, against
the last keyframe, with the prior built from the tracker's own motion estimate.

    from jaxglue.track import TrackerConfig, make_matcher, track
    from jaxglue.data.tum_format import read_tum
    seq = read_tum(Path("../shared/data/tum_fr1_rpy"))[0]
    res = track(seq, make_matcher("jaxglue", jaxglue.load("pretrained")), TrackerConfig(step=3))
    res.poses        # [F, 4, 4] camera-to-world estimates; res.records: per-frame inliers, losses, ms

Command line: ``python -m jaxglue.track --help`` (writes a run folder, see :mod:`.report`).
Modules: :mod:`.matchers` (one interface for jaxglue, mutual NN, FLANN, guided search),
:mod:`.motion` (constant velocity, IMU-grade increments), :mod:`.pose` (the motion from matches
with depth on either side), :mod:`.odometry` (the loop),
:mod:`.trajectory` (TUM files, ATE / RPE, evo), :mod:`.report` (run folder, table, pictures).
"""

from jaxglue.track.matchers import MATCHERS, make_matcher
from jaxglue.track.motion import ConstantVelocity, ImuIncrement, ImuModel, keyframe_pose_covariance
from jaxglue.track.pose import PoseConfig, estimate_pose
from jaxglue.track.odometry import FeatureStore, FrameRecord, TrackerConfig, TrackResult, track
from jaxglue.track.trajectory import (TrajectoryErrors, align_rigid, ate_rmse, evo_errors, read_tum, rpe_rmse,
                                      trajectory_errors, write_tum)

__all__ = ["MATCHERS", "make_matcher", "PoseConfig", "estimate_pose", "ConstantVelocity", "ImuIncrement", "ImuModel", "keyframe_pose_covariance", "FeatureStore",
           "FrameRecord", "TrackerConfig", "TrackResult", "track", "TrajectoryErrors", "align_rigid", "ate_rmse",
           "evo_errors", "read_tum", "rpe_rmse", "trajectory_errors", "write_tum"]
