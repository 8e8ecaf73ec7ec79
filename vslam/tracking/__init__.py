"""Tracking: one stereo frame at a time. ORB features with bucketing (`features`), row-band stereo matching with
sub-pixel disparity (`stereo_matching`), association of map points by projection (`association`), PnP RANSAC and
the robust stereo refinement (`motion`, on the whitened residuals of `whitened_stereo`), and the `Tracker` with its
constant-velocity motion model (`tracker`). No keyframe policy: that is local mapping's.

May import: geometry/, vslam.params. Never mapping/, loop/, backend/.
Crosses into it: a `LocalMap` (map-point arrays, the ids to search, the disparity offset), given by local mapping
each frame; out of it comes a `TrackedFrame`, and back, for the motion model, a `MotionUpdate`.

    tracked = tracker.track(index, left, right, mapping.local_map())
"""

from vslam.tracking.tracker import STAGES, LocalMap, MotionUpdate, TrackedFrame, Tracker

__all__ = ["STAGES", "LocalMap", "MotionUpdate", "TrackedFrame", "Tracker"]
