"""The exported map: the front-end's map points grouped by the keyframe that created them, kept in that keyframe's
camera frame (so a corrected keyframe pose moves its points), with their observations by later keyframes.

The front-end drops old keyframes' observations and compacts its map (renumbering point ids), so the points are
read while their creating keyframe still holds observations: after each keyframe, every keyframe still holding
them is (re)collected, the last collection (most refined positions) wins.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints


@dataclass
class MapChunk:
    """Points created by one keyframe, in its camera frame (m), grey values, and their observations (point index
    in the chunk, observing keyframe id, u, v left-image px)."""

    kf_id: int
    points_c: np.ndarray
    grey: np.ndarray
    obs_point: np.ndarray
    obs_kf: np.ndarray
    obs_uv: np.ndarray


class KeyframeMap:
    """Collects map points per creating keyframe during a run; assembles world points and observations at the end."""

    def __init__(self, min_observations: int = 2) -> None:
        self.min_observations = int(min_observations)
        self._grey: dict[int, np.ndarray] = {}
        self._chunks: dict[int, MapChunk] = {}
        self.keyframe_ms: list[float] = []  # per keyframe: the time add() took

    def add(self, kf: Keyframe, left: np.ndarray, log: KeyframeLog, points: MapPoints) -> None:
        """A new keyframe (with its left image): its grey values, then the points of the oldest keyframe still
        holding observations, collected for the last time (the next keyframe releases them); `collect` at the end
        takes the rest. The same chunks as collecting every keyframe each time: a chunk's last collection wins."""
        t0 = time.perf_counter()
        self.add_keyframe(kf, left)
        window = self._window(log)
        if window:
            self._chunks[window[0].id] = self._chunk(window[0], window, points)
        self.keyframe_ms.append((time.perf_counter() - t0) * 1e3)

    def add_keyframe(self, kf: Keyframe, left: np.ndarray) -> None:
        """Remember the grey value (uint8) of each feature of a new keyframe from its left image."""
        uv = kf.features.uv
        r = np.clip(np.rint(uv[:, 1]).astype(int), 0, left.shape[0] - 1)
        c = np.clip(np.rint(uv[:, 0]).astype(int), 0, left.shape[1] - 1)
        self._grey[kf.id] = np.asarray(left[r, c], dtype=np.uint8)

    @staticmethod
    def _window(log: KeyframeLog) -> list[Keyframe]:
        """The newest keyframes still holding their per-feature data, oldest first."""
        window: list[Keyframe] = []
        for kf in reversed(log.keyframes):
            if len(kf.point_ids) == 0 and len(kf.features.uv) == 0:
                break
            window.append(kf)
        window.reverse()
        return window

    def collect(self, log: KeyframeLog, points: MapPoints) -> None:
        """(Re)collect the points created by every keyframe still holding observations (ids are consistent now)."""
        window = self._window(log)
        for kf in window:
            self._chunks[kf.id] = self._chunk(kf, window, points)

    def _chunk(self, kf: Keyframe, window: list[Keyframe], points: MapPoints) -> MapChunk:
        """The live, near (not rotation-only) points created by `kf`, and their observations in `window`."""
        feat = np.flatnonzero((kf.point_ids >= 0) & (kf.point_ids < points.n))
        ids = kf.point_ids[feat]
        mine = points.alive[ids] & (points.first_kf[ids] == kf.id) & ~points.far[ids]
        feat, ids = feat[mine], ids[mine]
        order = np.argsort(ids)
        sorted_ids = ids[order]
        obs_p, obs_k, obs_uv = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros((0, 2))]
        for m in window:
            if m.id < kf.id or len(ids) == 0:
                continue
            k = np.minimum(np.searchsorted(sorted_ids, m.point_ids), len(ids) - 1)
            f = np.flatnonzero((m.point_ids >= 0) & (sorted_ids[k] == m.point_ids))
            obs_p.append(order[k[f]])
            obs_k.append(np.full(len(f), m.id, np.int64))
            obs_uv.append(np.asarray(m.features.uv[f], np.float64))
        R, t = kf.pose[:3, :3], kf.pose[:3, 3]
        grey = self._grey.get(kf.id)
        return MapChunk(
            kf.id, (points.pos[ids] - t) @ R,
            grey[feat] if grey is not None else np.full(len(feat), 128, np.uint8),
            np.concatenate(obs_p), np.concatenate(obs_k), np.concatenate(obs_uv),
        )

    def assemble(
        self, log: KeyframeLog, pose_of: Callable[[Keyframe], np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
        """World points (M, 3) m placed by pose_of(keyframe) -> T_w_kf, grey values (M,) uint8, and observations
        (point index, keyframe index in log order, u, v) of the points seen by >= min_observations keyframes."""
        ids = np.array([kf.id for kf in log.keyframes], dtype=np.int64)
        index = np.zeros(int(ids.max()) + 1 if len(ids) else 0, np.int64)
        index[ids] = np.arange(len(ids))
        pts, grey, op, ok, ouv = [], [], [], [], []
        offset = 0
        for kf in log.keyframes:
            ch = self._chunks.get(kf.id)
            if ch is None or len(ch.points_c) == 0:
                continue
            count = np.bincount(ch.obs_point, minlength=len(ch.points_c))
            keep = count >= self.min_observations
            new_index = np.cumsum(keep) - 1
            T = pose_of(kf)
            pts.append(ch.points_c[keep] @ T[:3, :3].T + T[:3, 3])
            grey.append(ch.grey[keep])
            sel = keep[ch.obs_point]
            op.append(new_index[ch.obs_point[sel]] + offset)
            ok.append(index[ch.obs_kf[sel]])
            ouv.append(ch.obs_uv[sel])
            offset += int(keep.sum())
        if not pts:
            e = np.zeros(0, np.int64)
            return np.zeros((0, 3)), np.zeros(0, np.uint8), (e, e, np.zeros(0), np.zeros(0))
        uv = np.concatenate(ouv)
        return np.concatenate(pts), np.concatenate(grey), (np.concatenate(op), np.concatenate(ok), uv[:, 0], uv[:, 1])
