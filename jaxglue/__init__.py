"""jaxglue: learned keypoint matching with an IMU/odometry motion prior, in JAX.

The functional core, in pipeline order:

* :mod:`jaxglue.imu` - IMU preintegration (Euler, midpoint, switched-linear-system) and the
  relative camera pose it predicts.
* :mod:`jaxglue.geometry` - SO(3)/SE(3), quaternions, the pinhole camera, depth sampling and
  the keypoint warp. Convention: ``T_AB`` maps camera-A points into camera B.
* :mod:`jaxglue.prior` - the spatial distribution prior (squared distances between predicted
  and detected keypoints) in a :class:`Prior` container.
"""

from jaxglue import checks, geometry, imu, prior
from jaxglue.imu import Preintegrated, preintegrate, preintegrate_with_covariance
from jaxglue.prior import (Prior, prior_from_depth, prior_from_epipolar, prior_from_homography,
                           prior_from_warps)

__version__ = "0.1.0"

__all__ = [
    "checks", "geometry", "imu", "prior",
    "Preintegrated", "preintegrate", "preintegrate_with_covariance",
    "Prior", "prior_from_depth", "prior_from_epipolar", "prior_from_homography", "prior_from_warps",
    "__version__",
]
