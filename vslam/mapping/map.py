"""Map points (world positions with information matrices, descriptors, visibility counts) and keyframes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vslam.geometry.batched_3x3 import inverse_sym_3x3
from vslam.geometry.int_sets import unique_ints
from vslam.tracking.features import Features
from vslam.tracking.stereo_matching import StereoDepth
from vslam.geometry.camera import StereoCamera


@dataclass
class KeyframeObservations:
    """What a keyframe measured of its map points, kept for its whole life (about 30 kB) so a bundle adjustment can
    hold it fixed beside newer keyframes: map-point id (M,), pixel (M, 2), right column (M,) px (nan: none), stereo
    and far flags (M,), ORB octave (M,)."""

    point_ids: np.ndarray
    uv: np.ndarray
    u_right: np.ndarray
    stereo: np.ndarray
    far: np.ndarray
    octave: np.ndarray

    def add_disparity(self, step: float, bf: float, far_depth: float, min_disparity: float, per_u: float = 0.0,
                      cx: float = 0.0) -> None:
        """Follow a change of the disparity offset by step + per_u (u - cx) px (u the left column, cx the principal
        point, px) as correct_depth does to a keyframe's stereo: right columns move by minus that; stereo only where
        the new disparity >= min_disparity px; far flags from the new depth bf / d against far_depth (m)."""
        s = np.flatnonzero(self.stereo)
        self.u_right[s] -= step + per_u * (self.uv[s, 0] - cx)
        d = self.uv[s, 0] - self.u_right[s]
        self.stereo[s] = d >= min_disparity
        self.far[s] = bf / np.maximum(d, 1e-9) > far_depth
        self.u_right[s[d < min_disparity]] = np.nan

    def remap(self, new_id: np.ndarray) -> None:
        """Follow a map compaction (new id per old id, -1: dropped); dropped points become -1."""
        has = self.point_ids >= 0
        self.point_ids[has] = new_id[self.point_ids[has]]


@dataclass
class Keyframe:
    """A keyframe: its id, frame index, pose T_w_c, features, stereo depths and map-point id per feature (-1: none)."""

    id: int
    frame_index: int
    pose: np.ndarray
    features: Features
    stereo: StereoDepth
    point_ids: np.ndarray
    kept: KeyframeObservations | None = None  # set when the per-feature data is released

    def observations(self) -> KeyframeObservations:
        """Its measurements of map points (the kept ones once the per-feature data is released)."""
        if self.kept is not None:
            return self.kept
        f = np.flatnonzero(self.point_ids >= 0)
        return KeyframeObservations(self.point_ids[f], self.features.uv[f], self.stereo.u_right[f],
                                    self.stereo.valid[f], self.stereo.far[f], self.features.octave[f])

    def release_observations(self) -> None:
        """Drop the per-feature data (about 250 kB) once the keyframe has left every window that reads it; the
        pose (trajectory, pose graph) and the measurements of its map points (`kept`) stay."""
        if self.kept is None:
            o = self.observations()
            self.kept = KeyframeObservations(o.point_ids.copy(), o.uv.astype(np.float32), o.u_right.astype(np.float32),
                                             o.stereo.copy(), o.far.copy(), o.octave.astype(np.int8))
        self.features = Features.empty()
        self.stereo = StereoDepth(*(np.zeros(0, a.dtype) for a in vars(self.stereo).values()))
        self.point_ids = np.zeros(0, np.int64)


def stereo_point_covariance(
    camera: StereoCamera, uv: np.ndarray, disparity: np.ndarray, sigma_px: np.ndarray, sigma_d: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in the left camera frame (m) and their covariances (N, 3, 3) from pixels, disparity and
    their 1-sigma noise, by first-order propagation through X = b/d (u - cx, (v - cy) fx/fy, fx)."""
    b, fx, fy = camera.baseline, camera.fx, camera.fy
    k = b / disparity
    du, dv = uv[:, 0] - camera.cx, uv[:, 1] - camera.cy
    X = np.stack([k * du, k * dv * fx / fy, k * fx], axis=1)
    J = np.zeros((len(uv), 3, 3))
    J[:, 0, 0] = k
    J[:, 1, 1] = k * fx / fy
    J[:, :, 2] = -X / disparity[:, None]
    S = np.zeros((len(uv), 3, 3))
    S[:, 0, 0] = S[:, 1, 1] = sigma_px**2
    S[:, 2, 2] = sigma_d**2
    return X, J @ S @ np.swapaxes(J, 1, 2)


class MapPoints:
    """Growable arrays of map points: position (world, m), information (3x3, 1/m^2), descriptor, last observed
    angle/octave/distance (for orientation and scale checks), visibility counters and keyframe bookkeeping."""

    OBSERVERS = 4

    def __init__(self, capacity: int = 8192):
        self.n = 0
        self.pos = np.zeros((capacity, 3))
        self.info = np.zeros((capacity, 3, 3))
        self.desc = np.zeros((capacity, 32), np.uint8)
        self.angle = np.zeros(capacity)
        self.octave = np.zeros(capacity, np.int32)
        self.ref_distance = np.ones(capacity)  # camera distance at the octave `octave` was seen
        self.n_visible = np.zeros(capacity, np.int32)
        self.n_found = np.zeros(capacity, np.int32)
        self.first_kf = np.zeros(capacity, np.int32)
        self.last_kf = np.zeros(capacity, np.int32)
        self.n_obs = np.zeros(capacity, np.int32)
        # The last OBSERVERS keyframes that observed each point (ring buffer, -1 empty): the covisibility the
        # local map is chosen by.
        self.kf_obs = np.full((capacity, self.OBSERVERS), -1, np.int32)
        self.far = np.zeros(capacity, bool)
        self.alive = np.zeros(capacity, bool)
        # Points whose counters changed since the last cull (count_visible, count_found, observe): with the points
        # whose age crossed a threshold, the only ones whose cull verdict can have changed.
        self.touched = np.zeros(capacity, bool)
        self._culled: tuple[int, float, int] | None = None  # (newest keyframe, ratio, after) of the last cull
        # Per keyframe id: the ids of the points whose kf_obs got that keyframe (chunks, joined and renumbered at
        # compact): a superset of the points listing it now, so a query of a few keyframes reads their own points,
        # not every point of the map (which grows with the distance driven).
        self._written: list[list[np.ndarray]] = []

    def _note_observers(self, ids: np.ndarray, kf_id: int) -> None:
        """Remember that kf_obs of points `ids` got keyframe kf_id."""
        while len(self._written) <= kf_id:
            self._written.append([])
        self._written[kf_id].append(np.array(ids, np.int32))  # (ids stay below 2^31: 16 GB of points)

    def _grow(self, extra: int) -> None:
        need = self.n + extra
        cap = len(self.pos)
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)
        for name, value in vars(self).items():
            if isinstance(value, np.ndarray):
                grown = np.full((new_cap,) + value.shape[1:], -1 if name == "kf_obs" else 0, value.dtype)
                grown[:cap] = value
                setattr(self, name, grown)

    def add(
        self, pos: np.ndarray, cov: np.ndarray, desc: np.ndarray, angle: np.ndarray, octave: np.ndarray,
        distance: np.ndarray, far: np.ndarray, kf_id: int,
    ) -> np.ndarray:
        """Append points (world positions, covariances); returns their ids (M,)."""
        m = len(pos)
        self._grow(m)
        ids = np.arange(self.n, self.n + m)
        self.pos[ids] = pos
        self.info[ids] = inverse_sym_3x3(cov)
        self.desc[ids] = desc
        self.angle[ids] = angle
        self.octave[ids] = octave
        self.ref_distance[ids] = distance
        self.n_visible[ids] = 1
        self.n_found[ids] = 1
        self.first_kf[ids] = kf_id
        self.last_kf[ids] = kf_id
        self.n_obs[ids] = 1
        self.kf_obs[ids] = -1
        self.kf_obs[ids, 0] = kf_id
        self.far[ids] = far
        self.alive[ids] = True
        self.n += m
        self._note_observers(ids, kf_id)
        return ids

    def fuse(self, ids: np.ndarray, pos: np.ndarray, cov: np.ndarray) -> None:
        """Fuse new position measurements (world, m) with covariances into points `ids` (information form)."""
        info_new = inverse_sym_3x3(cov)
        info_sum = self.info[ids] + info_new
        rhs = np.einsum("nij,nj->ni", self.info[ids], self.pos[ids]) + np.einsum("nij,nj->ni", info_new, pos)
        self.pos[ids] = np.einsum("nij,nj->ni", inverse_sym_3x3(info_sum), rhs)
        self.info[ids] = info_sum

    def compact(self, keep: np.ndarray) -> np.ndarray:
        """Keep only the points where `keep` (n,) is set, renumbered in order; returns the new id of every old id
        (-1 for removed points), for remapping references."""
        new_id = np.full(self.n, -1, np.int64)
        kept = np.flatnonzero(keep[: self.n])
        new_id[kept] = np.arange(len(kept))
        for name, value in vars(self).items():
            if isinstance(value, np.ndarray):
                value[: len(kept)] = value[kept]
        self.alive[len(kept) : self.n] = False
        self.n = len(kept)
        for chunks in self._written:
            if chunks:
                ids = new_id[np.concatenate(chunks)]
                chunks[:] = [ids[ids >= 0].astype(np.int32)]
        return new_id

    def covariance(self, ids: np.ndarray) -> np.ndarray:
        """Position covariances (M, 3, 3) in m^2 of points `ids`."""
        return inverse_sym_3x3(self.info[ids])

    def id_range(self, kf_lo: int, kf_hi: int) -> tuple[int, int]:
        """[a, b): the ids of the points first made by keyframes kf_lo..kf_hi (points are appended in keyframe order,
        so first_kf ascends with the id), by bisection, not a scan of the map."""
        first = self.first_kf[: self.n]
        key = first.dtype.type  # (a key of another dtype would make numpy convert the whole array first)
        return int(np.searchsorted(first, key(kf_lo), "left")), int(np.searchsorted(first, key(kf_hi), "right"))

    def count_visible(self, ids: np.ndarray) -> None:
        """Count one more frame in whose view points `ids` (unique) were (the culling's denominator)."""
        self.n_visible[ids] += 1
        self.touched[ids] = True

    def count_found(self, ids: np.ndarray) -> None:
        """Count one more frame that matched points `ids` (unique) (the culling's numerator)."""
        self.n_found[ids] += 1
        self.touched[ids] = True

    def observe(self, ids: np.ndarray, kf_id: int) -> None:
        """Record that keyframe `kf_id` observes points `ids` (unique): observation count, last keyframe, observers."""
        self.kf_obs[ids, self.n_obs[ids] % self.OBSERVERS] = kf_id
        self.n_obs[ids] += 1
        self.touched[ids] = True
        self.last_kf[ids] = kf_id
        self._note_observers(ids, kf_id)

    def observed_by(self, kf_ids: np.ndarray, n_keyframes: int) -> np.ndarray:
        """Ids of live points that one of keyframes `kf_ids` observed (among their last OBSERVERS observers)."""
        lut = np.zeros(n_keyframes + 1, bool)  # the last slot stands for -1 (no observer)
        lut[kf_ids] = True
        chunks = [c for k in unique_ints(np.asarray(kf_ids, np.int64)) if 0 <= k < len(self._written)
                  for c in self._written[k]]
        if not chunks:
            return np.zeros(0, np.int64)
        ids = np.concatenate(chunks)
        if 16 * len(ids) < self.n:  # a few keyframes of a large map: sort their ids
            cand = unique_ints(ids).astype(np.int64)
        else:  # a small map: mark them (cheaper than the sort while the map is not much larger)
            mark = np.zeros(self.n, bool)
            mark[ids] = True
            cand = np.flatnonzero(mark)
        # (ascending, as a scan of the whole map gives them)
        return cand[self.alive[cand] & lut[self.kf_obs[cand]].any(axis=1)]

    def observer_counts(self, ids: np.ndarray, n_keyframes: int) -> np.ndarray:
        """Per keyframe (n_keyframes,), how many of points `ids` it observed: the covisibility of a frame."""
        obs = self.kf_obs[ids].ravel()
        return np.bincount(obs[obs >= 0], minlength=n_keyframes)

    def local_ids(self, newest_kf: int, window: int) -> np.ndarray:
        """Ids of live points observed by one of the last `window` keyframes."""
        sl = slice(0, self.n)
        return np.flatnonzero(self.alive[sl] & (self.last_kf[sl] > newest_kf - window))

    def cull(self, newest_kf: int, min_found_ratio: float, after_keyframes: int) -> int:
        """Kill points found in too few of the frames that should have seen them, or seen by a single keyframe
        long enough ago; returns how many were culled.

        A point's verdict changes only when its counters change or its age (newest_kf - first_kf) reaches
        after_keyframes or twice that; so after the first cull only the touched points and those whose age crossed
        a threshold since the last cull are judged (first_kf ascends with the id: each age is one id range), with
        the verdicts of judging every point."""
        key = (float(min_found_ratio), int(after_keyframes))
        if self._culled is None or self._culled[1:] != key or newest_kf <= self._culled[0]:
            idx = np.arange(self.n)
        else:
            last = self._culled[0]
            ranges = [np.arange(*self.id_range(last - a + 1, newest_kf - a))
                      for a in (after_keyframes, 2 * after_keyframes)]
            idx = unique_ints(np.concatenate([np.flatnonzero(self.touched[: self.n])] + ranges))
        age = newest_kf - self.first_kf[idx]
        ratio = self.n_found[idx] / np.maximum(self.n_visible[idx], 1)
        bad = self.alive[idx] & (age >= after_keyframes) & (
            (ratio < min_found_ratio) | (self.n_obs[idx] < 2) & (age >= 2 * after_keyframes))
        self.alive[idx[bad]] = False
        self.touched[: self.n] = False
        self._culled = (int(newest_kf), *key)
        return int(bad.sum())


@dataclass
class KeyframeLog:
    """All keyframes made so far (newest last) and the odometry edges joining consecutive ones: (i, j, 6x6
    information in [rot, trans] order from the tracking refinement of keyframe j)."""

    keyframes: list[Keyframe] = field(default_factory=list)
    edges: list[tuple[int, int, np.ndarray]] = field(default_factory=list)
    # Map reuse: (old keyframe id, new keyframe id, information) where a new keyframe tracked the points of a
    # keyframe of an earlier pass; in the pose graph beside the odometry edges (ORB-SLAM's covisibility edges).
    covisibility_edges: list[tuple[int, int, np.ndarray]] = field(default_factory=list)

    def odometry_edges(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """Edges (i, j, Z_ij = X_i^-1 X_j from the current, bundle-adjusted keyframe poses, information): the
        consecutive keyframes' and then the covisibility edges."""
        from vslam.geometry.se3 import se3_inverse

        poses = {kf.id: kf.pose for kf in self.keyframes}
        return [(i, j, se3_inverse(poses[i]) @ poses[j], info) for i, j, info in self.edges + self.covisibility_edges]
