"""Local mapping: the map and what each tracked frame does to it. Keyframes, map points and the keyframe log
(`map`), covisibility and the local map (`covisibility`), the keyframe policy, insertion, culling and compaction
(`keyframes`), the windowed bundle adjustment (`local_ba`, its compiled kernels `bundle_kernels`; its jobs
`bundle_jobs`, solved in a child process by `bundle_worker`), the disparity offset as one self-calibration step of local mapping (`disparity_offset`), the
`LocalMapping` stage (`local_mapping`), and the map a run exports (`keyframe_map`).

May import: tracking/ (its types: Features, StereoDepth, TrackedFrame), geometry/, vslam.params. Never loop/,
backend/, the pipeline.
Crosses into it: a `TrackedFrame` from tracking; out of it comes a `FrameResult` (with the new keyframe, if any).

    res = mapping.process(tracked)        # FrameResult: final pose T_w_c, status, keyframe, timings
"""

from vslam.mapping.local_mapping import FrameResult, LocalMapping
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints

__all__ = ["FrameResult", "LocalMapping", "Keyframe", "KeyframeLog", "MapPoints"]
