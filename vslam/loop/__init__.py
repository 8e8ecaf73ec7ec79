"""Loop closure: bag-of-binary-words place recognition over keyframes, then PnP RANSAC + two-view stereo BA check.

Usage (the pipeline), with `camera` the rectified StereoCamera of the sequence:
    det = LoopDetector(LoopConfig(), camera)
    for each new keyframe:
        for c in det.add_keyframe(kf_id, uv, descriptors, points_c):
            graph.add_edge(c.i, c.j, c.T_ij, c.information, kind="loop")
    at the end: det.flush() (only matters for sequences shorter than the vocabulary's training keyframes).
Frames: T_ij ≈ X_i^-1 X_j maps query (j) camera coordinates to the older keyframe's (i); tangent order
[rotation, translation] like every vslam pose-graph edge.
"""

from vslam.loop.detector import LoopConfig, LoopConstraint, LoopDetector
from vslam.loop.database import BowDatabase
from vslam.loop.verification import KeyframeFeatures, RelativePose, match_descriptors, verify_relative_pose
from vslam.loop.vocabulary import BinaryVocabulary

__all__ = [
    "LoopConfig",
    "LoopConstraint",
    "LoopDetector",
    "BinaryVocabulary",
    "BowDatabase",
    "KeyframeFeatures",
    "RelativePose",
    "match_descriptors",
    "verify_relative_pose",
]
