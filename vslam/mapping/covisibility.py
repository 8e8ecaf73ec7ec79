"""Covisibility: which keyframes share map points with the last tracked frame, its reference keyframe, and the
local map (the map-point ids the next frame searches)."""

from __future__ import annotations

import numpy as np

from vslam.geometry.int_sets import unique_ints
from vslam.geometry.se3 import se3_inverse, se3_log
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints
from vslam.params import MapParams


def earlier_pass(kf_ids: np.ndarray, kf_frames: np.ndarray, n_keyframes: int, frame_index: int,
                 params: MapParams) -> np.ndarray:
    """Which keyframes (ids (K,), their frame indices (K,)) belong to an earlier pass than frame `frame_index`, when
    the map holds n_keyframes: those not among the newest local_keyframes, and those made more than
    local_keyframes * keyframe_max_frames frames ago (after a long revisit without new keyframes, the newest
    keyframes are an earlier pass's too: the end of a clip driven back and forth)."""
    recent_frames = params.local_keyframes * params.keyframe_max_frames
    return (kf_ids < n_keyframes - params.local_keyframes) | (kf_frames < frame_index - recent_frames)


class Covisibility:
    """The last tracked frame's covisible keyframes (those that observed most of its inliers) and among them the
    reference keyframe (the most); with map.reuse_map off, the newest keyframes stand in for both."""

    def __init__(self, log: KeyframeLog, points: MapPoints, params: MapParams):
        self.log, self.points, self.params = log, points, params
        self.covisible = np.zeros(0, np.int64)
        self.reference_id = 0
        self.hint = np.zeros(0, np.int64)  # keyframes a loop closure joined to the current place (and neighbours)
        self._hint_frames = 0
        self._frame_index = 0  # index of the last tracked frame

    @property
    def reference_keyframe(self) -> Keyframe:
        """The keyframe the last frame shares most map points with (the newest one without map reuse)."""
        if not self.params.reuse_map:
            return self.log.keyframes[-1]
        return self.log.keyframes[min(self.reference_id, len(self.log.keyframes) - 1)]

    def local_map_ids(self) -> np.ndarray:
        """Map-point ids to search in a new frame: those observed by the last frame's covisible keyframes, the
        reference's neighbours and the newest keyframes (map.reuse_map), else those seen by the last N keyframes."""
        mp = self.params
        newest = self.log.keyframes[-1].id
        if not mp.reuse_map:
            return self.points.local_ids(newest, mp.local_keyframes)
        n_kf = len(self.log.keyframes)
        r = self.reference_id
        kfs = np.concatenate([self.covisible, np.arange(max(0, r - 2), min(n_kf, r + 3)),
                              np.arange(max(0, newest - 2), newest + 1), self.hint])
        return self.points.observed_by(kfs, n_kf)

    HINT_FRAMES = 10  # frames a loop's keyframes stay in the local map unless tracking's covisibility keeps them

    def add_hint(self, kf_ids: np.ndarray) -> None:
        """Search the points of keyframes kf_ids (and their +-2 neighbours) for the next HINT_FRAMES frames: after a
        loop closure moved the map, the place's older keyframes are not yet covisible with the current frame."""
        n_kf = len(self.log.keyframes)
        near = (np.asarray(kf_ids, np.int64)[:, None] + np.arange(-2, 3)[None, :]).ravel()
        self.hint = unique_ints(np.concatenate([self.hint, near[(near >= 0) & (near < n_kf)]]))
        self._hint_frames = self.HINT_FRAMES

    def update(self, inlier_ids: np.ndarray, frame_index: int = 0) -> None:
        """Covisible keyframes (the local map's) and the reference keyframe from the inlier points of tracked frame
        `frame_index`."""
        self._frame_index = int(frame_index)
        if self._hint_frames > 0:
            self._hint_frames -= 1
            if self._hint_frames == 0:
                self.hint = np.zeros(0, np.int64)
        if len(inlier_ids) == 0 or not self.params.reuse_map:
            return
        counts = self.points.observer_counts(inlier_ids, len(self.log.keyframes))
        order = np.argsort(-counts, kind="stable")[: self.params.local_keyframes]
        self.covisible = order[counts[order] > 0]
        if len(self.covisible):
            best = counts[self.covisible[0]]
            self.reference_id = int(np.flatnonzero(counts == best)[-1])  # the newest among equals

    def connected_keyframes(self, kf: Keyframe) -> np.ndarray:
        """Ids of the keyframes that observed map points keyframe `kf` tracked (its covisible keyframes)."""
        ids = kf.point_ids[kf.point_ids >= 0]
        obs = unique_ints(self.points.kf_obs[ids])
        return obs[(obs >= 0) & (obs != kf.id)]

    def _old_covisible(self) -> np.ndarray:
        """Ids of the last frame's covisible keyframes of an earlier pass (see `earlier_pass`)."""
        if len(self.covisible) == 0:
            return self.covisible
        frames = np.array([self.log.keyframes[int(k)].frame_index for k in self.covisible])
        return self.covisible[earlier_pass(self.covisible, frames, len(self.log.keyframes), self._frame_index,
                                           self.params)]

    def nearest_old_keyframe(self, pose: np.ndarray) -> Keyframe | None:
        """Map reuse: the covisible keyframe of an earlier pass (`earlier_pass`) nearest to pose T_w_c, None when
        the last frame saw none."""
        old = self._old_covisible()
        if len(old) == 0:
            return None
        centres = np.array([self.log.keyframes[int(k)].pose[:3, 3] for k in old])
        return self.log.keyframes[int(old[np.argmin(np.linalg.norm(centres - pose[:3, 3], axis=1))])]

    def covered_by_old_keyframe(self, pose: np.ndarray) -> bool:
        """Map reuse: a keyframe of an earlier pass (`earlier_pass`), covisible with this frame, lies within
        map.redundant_translation m and map.redundant_rotation_deg of pose T_w_c."""
        mp = self.params
        for k in self._old_covisible():
            rel = se3_inverse(self.log.keyframes[int(k)].pose) @ pose
            if (np.linalg.norm(rel[:3, 3]) < mp.redundant_translation
                    and np.degrees(np.linalg.norm(se3_log(rel)[:3])) < mp.redundant_rotation_deg):
                return True
        return False
