"""Stereo visual-odometry front-end: ORB features with bucketing, row-band stereo matching with sub-pixel disparity,
map-point tracking by projection, PnP RANSAC, robust stereo refinement, keyframes and a windowed bundle adjustment.

    odometry = StereoOdometry(sequence.camera, FrontendParams())
    result = odometry.process(index, left, right)      # FrameResult: pose T_w_c, status, Hessian, timings
    odometry.log.odometry_edges()                       # keyframe edges (i, j, Z_ij, information [rot, trans])
"""

from vslam.mapping.local_mapping import STAGES, FrameResult, StereoOdometry
from vslam.params import (
    FeatureParams,
    FrontendParams,
    MapParams,
    MotionParams,
    StereoParams,
    TrackingParams,
)

__all__ = [
    "STAGES",
    "FrameResult",
    "StereoOdometry",
    "FrontendParams",
    "FeatureParams",
    "StereoParams",
    "TrackingParams",
    "MotionParams",
    "MapParams",
]
