"""Loop closing: bag-of-binary-words place recognition over keyframes (`vocabulary`, `database`, `detector`), their
geometric verification (`verification`: PnP RANSAC, then local mapping's bundle adjustment on the two keyframes),
and the loop-closing stage (`closing`: the keyframe pose graph, optimised by backend/ when loops arrive, and the
per-frame corrections).

May import: mapping/ (Keyframe, KeyframeLog, the FrameResult of a frame; local_ba's solve_bundle), tracking/
(descriptor distances), backend/, geometry/. Never the pipeline.
Crosses into it: a `FrameResult` of local mapping (with its keyframe, if any); out of it, the frame's pose in the
loop-corrected world.

Usage (the pipeline), with `camera` the rectified StereoCamera of the sequence:
    closing = LoopClosing(camera, LoopConfig())
    for each frame: pose = closing.process(res, mapping)
    at the end: closing.finish(mapping.log); closing.frame_poses()
The detector alone: det = LoopDetector(LoopConfig(), camera); det.add_keyframe(kf_id, uv, descriptors, points_c)
gives LoopConstraints c (graph.add_edge(c.i, c.j, c.T_ij, c.information, kind="loop")); det.flush() at the end.
Frames: T_ij ≈ X_i^-1 X_j maps query (j) camera coordinates to the older keyframe's (i); tangent order
[rotation, translation] like every vslam pose-graph edge.
"""

from vslam.loop.closing import LoopClosing
from vslam.loop.detector import LoopConfig, LoopConstraint, LoopDetector
from vslam.loop.database import BowDatabase
from vslam.loop.verification import KeyframeFeatures, RelativePose, match_descriptors, verify_relative_pose
from vslam.loop.vocabulary import BinaryVocabulary

__all__ = [
    "LoopClosing",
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
