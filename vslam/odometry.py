"""Stereo visual odometry: tracking and local mapping without loop closing, one call per stereo pair (for tests,
benchmarks and scripts; the pipeline calls the two stages itself).

    vo = StereoOdometry(sequence.camera, FrontendParams())
    result = vo.process(index, left, right)      # FrameResult: pose T_w_c, status, Hessian, timings
    ahead = vo.extract_ahead(left2, right2)      # optional: the next pair's features start in the workers ...
    vo.process(index + 1, left2, right2, ahead)  # ... while this one is tracked
    vo.log.odometry_edges()                      # keyframe edges (i, j, Z_ij, information [rot, trans])
"""

from __future__ import annotations

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.mapping.local_mapping import FrameResult, LocalMapping
from vslam.params import FrontendParams
from vslam.tracking.tracker import STAGES, PendingFeatures, Tracker

__all__ = ["STAGES", "FrameResult", "StereoOdometry"]


class StereoOdometry:
    """A Tracker and its LocalMapping; `process` tracks one stereo pair and lets local mapping follow."""

    def __init__(self, camera: StereoCamera, params: FrontendParams | None = None):
        self.params = params or FrontendParams()
        self.tracker = Tracker(camera, self.params)
        self.mapping = LocalMapping(camera, self.params)
        # The parts that scripts read (each one object for the whole run).
        self.extractor = self.tracker.extractor
        self.log, self.points, self.offset = self.mapping.log, self.mapping.points, self.mapping.offset
        self.bundle_worker = self.mapping.bundle_worker  # the BA's child process (None: solved in this process)

    def extract_ahead(self, left: np.ndarray, right: np.ndarray) -> PendingFeatures:
        """Start extracting the features of a later stereo pair (uint8 rectified images) in the worker threads."""
        return self.tracker.extract_ahead(left, right)

    def process(self, index: int, left: np.ndarray, right: np.ndarray,
                pending: PendingFeatures | None = None) -> FrameResult:
        """Estimate T_w_c of stereo pair `index` (uint8 rectified left/right images) and update the map; `pending`:
        its features started by `extract_ahead` (None: extracted now)."""
        res = self.mapping.process(self.tracker.track(index, left, right, self.mapping.local_map(), pending))
        self.tracker.follow(res.motion)
        return res

    @property
    def pose(self) -> np.ndarray:
        """The last frame's T_w_c (after local mapping)."""
        return self.tracker.pose

    @property
    def velocity(self) -> np.ndarray:
        """The motion model's last step T_{k-1}^-1 T_k."""
        return self.tracker.velocity

    @property
    def n_lost(self) -> int:
        """Frames reported lost so far."""
        return self.tracker.n_lost

    def close(self) -> None:
        """Apply a pending bundle adjustment and stop the worker threads and process."""
        self.tracker.close()
        self.mapping.close()
