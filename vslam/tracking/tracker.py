"""Tracking of one stereo frame against the local map: ORB features, stereo depths, association by projection,
PnP RANSAC, robust stereo refinement, and the constant-velocity motion model that predicts the next frame."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse
from vslam.geometry.so3 import project_to_so3, rotation_angle
from vslam.params import FrontendParams
from vslam.tracking.block_stereo import CoarseDisparity, coarse_disparity, match_stereo_block
from vslam.tracking.association import Projection, match_brute_force, match_by_projection, project_points
from vslam.tracking.features import Features, OrbExtractor
from vslam.tracking.motion import PoseEstimate, pnp_ransac, refine_pose
from vslam.tracking.stereo_matching import StereoDepth, correct_depth, match_stereo, point_is_far

# Per-frame stages: tracking times the first five, local mapping "map" and "ba" (the windowed bundle adjustment).
STAGES = ("orb", "stereo", "track", "ransac", "refine", "map", "ba")


class StageTimer:
    """Accumulates elapsed milliseconds per stage name."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {s: 0.0 for s in STAGES}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        """Charge the time since the previous lap to `stage`."""
        now = time.perf_counter()
        self.ms[stage] += (now - self._t) * 1e3
        self._t = now


@dataclass
class LocalMap:
    """What tracking reads of the map, handed over by local mapping each frame: the map-point arrays (MapPoints:
    pos, desc, angle, octave, ref_distance, covariance(ids); tracking counts n_visible), the ids to search, and the
    disparity offset (px) the stereo depths are corrected by. `empty`: no keyframe yet, the frame starts the map.
    `disparity_per_u`: the offset's column term (px per px of u - cx). `world_correction`: local mapping moved its
    keyframes and points into the loop-corrected world since the last frame; the last pose follows (T <- W T)."""

    points: Any
    ids: np.ndarray
    disparity_offset: float = 0.0
    empty: bool = False
    disparity_per_u: float = 0.0  # px per px: the offset's term across the image, + per_u (u - cx)
    world_correction: np.ndarray | None = None  # 4x4 W: the map moved by W since the last frame (a loop closed)


@dataclass
class TrackedFrame:
    """One tracked frame: pose T_w_c, status ('init', 'ok' or 'lost'), features and stereo depths, the inlier
    map-point ids and their feature indices, the refinement Hessian (6x6, [rot, trans]) and the stage timer."""

    index: int
    pose: np.ndarray
    status: str
    features: Features
    depth: StereoDepth
    inlier_ids: np.ndarray
    inlier_feat: np.ndarray
    hessian: np.ndarray | None = None
    n_matches: int = 0
    n_inliers: int = 0
    search: str = ""
    timer: StageTimer = field(default_factory=StageTimer)


def rigid(T: np.ndarray) -> np.ndarray:
    """T (4, 4) with its rotation projected back onto SO(3): poses re-expressed through a keyframe whose rotation
    carries rounding would otherwise pass the error on, doubling it at every bundle adjustment."""
    out = T.copy()
    out[:3, :3] = project_to_so3(T[:3, :3])
    return out


RightStage = Callable[[np.ndarray, np.ndarray], Any]  # (left, right) images -> what stereo matching needs of the right


class PendingFeatures:
    """The extraction of one stereo pair, started in the tracker's worker threads before the pair is tracked
    (`Tracker.extract_ahead`): while frame k is tracked, frame k+1's features are already being extracted. The
    right image's part is `right_stage` (its ORB features, or the coarse block-matching disparities)."""

    def __init__(self, extractor: OrbExtractor, pool: ThreadPoolExecutor, left: np.ndarray, right: np.ndarray,
                 right_stage: RightStage):
        self._extractor, self._left_image = extractor, left
        self.left_future: Future = pool.submit(extractor.extract, left)
        self.right_future: Future = pool.submit(right_stage, left, right)

    def left(self) -> Features:
        """The left image's features: waited for, or extracted in this thread if no worker has started them."""
        if self.left_future.cancel():
            return self._extractor.extract(self._left_image)
        return self.left_future.result()


@dataclass
class KeyframeCorrection:
    """A keyframe moved by local mapping from T_w_kf `old` to `new`: poses tracked relative to it follow it."""

    old: np.ndarray
    new: np.ndarray

    def move(self, T_w_c: np.ndarray) -> np.ndarray:
        """T_w_c re-expressed through the moved keyframe (relative to it, so corrections do not compound)."""
        return rigid(self.new @ (se3_inverse(self.old) @ T_w_c))


@dataclass
class MotionUpdate:
    """What local mapping did to the frame tracking estimated, for the motion model: the frame's final pose T_w_c,
    the pose the velocity steps to (before a disparity-offset rebase), the bundle adjustment's correction of the
    previous frame's pose (None: unchanged) and the velocity's translation scale after a rebase (None: 1)."""

    pose: np.ndarray
    step_pose: np.ndarray
    previous: KeyframeCorrection | None = None
    velocity_scale: float | None = None


def lower_thread_priority(increment: int) -> None:
    """Raise the calling thread's nice value by `increment` (Linux schedules threads by their own nice value);
    nothing where the platform does not allow it."""
    if increment <= 0:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + increment)
    except (OSError, AttributeError):
        pass


class Tracker:
    """Tracks each stereo pair against the local map; the constant-velocity model predicts the next pose."""

    def __init__(self, camera: StereoCamera, params: FrontendParams | None = None):
        self.camera = camera
        self.params = params or FrontendParams()
        self.extractor = OrbExtractor(self.params.features)
        self.scales = self.extractor.scales
        self.pose = np.eye(4)  # last T_w_c
        self.velocity = np.eye(4)  # T_{k-1}^-1 T_k of the last step
        self.n_lost = 0
        self._restart_motion = False  # the last frame was found by the descriptor fallback: no velocity from it
        # Extraction workers (the right image of the frame being tracked, both images of the next pair) and one
        # worker for the stereo matching, so that the frame being tracked never queues behind the next one.
        threads = self.params.tracking.worker_threads
        nice = self.params.tracking.extraction_nice
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="vslam-orb",
                                        initializer=lower_thread_priority, initargs=(nice,)) if threads else None
        self._stereo_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vslam-stereo") if threads else None

    def extract_ahead(self, left: np.ndarray, right: np.ndarray) -> PendingFeatures | None:
        """Start extracting the features of a stereo pair (uint8 rectified images) that `track` will get later
        (None without worker threads: `track` extracts them)."""
        if self._pool is None:
            return None
        return PendingFeatures(self.extractor, self._pool, left, right, self._right_stage)

    def _right_stage(self, left: np.ndarray, right: np.ndarray) -> Features | CoarseDisparity:
        """What stereo matching needs of the right image (uint8): its ORB features (stereo.method 'descriptor') or
        the pair's coarse block-matching disparities ('block')."""
        if self.params.stereo.method == "block":
            return coarse_disparity(left, right, self.params.stereo)
        return self.extractor.extract(right)

    def _submit(self, pool: ThreadPoolExecutor | None, fn: Callable[..., Any], *args: Any) -> Future:
        """fn(*args) in `pool`'s worker, or run now in this thread when there is no pool (a finished Future)."""
        if pool is not None:
            return pool.submit(fn, *args)
        done: Future = Future()
        done.set_result(fn(*args))
        return done

    def track(self, index: int, left: np.ndarray, right: np.ndarray, local_map: LocalMap,
              pending: PendingFeatures | None = None) -> TrackedFrame:
        """Estimate T_w_c of stereo pair `index` (uint8 rectified left/right images) against `local_map`; `pending`:
        the pair's extraction started earlier by `extract_ahead` (None: extracted now)."""
        timer = StageTimer()
        # The right image is extracted in a worker thread (OpenCV releases the GIL, so both cores work), which then
        # matches the stereo pair while this thread tracks the map in the left image: tracking and PnP RANSAC need
        # only left features, the refinement waits for the depths. With `pending`, both images were started while
        # the previous frame was tracked (the workers keep both cores busy). "orb" times the left extraction (or
        # the wait for it), "stereo" the wait for the worker (right extraction and stereo matching beyond what
        # overlapped).
        if pending is None:
            fut_r = self._submit(self._pool, self._right_stage, left, right)
            feats = self.extractor.extract(left)
        else:
            fut_r = pending.right_future
            feats = pending.left()
        timer.lap("orb")
        fut_depth = self._submit(self._stereo_pool, self._match_stereo, feats, fut_r, left, right,
                                 local_map.disparity_offset, local_map.disparity_per_u)
        none = np.zeros(0, np.int64)
        if local_map.empty:
            depth = fut_depth.result()
            timer.lap("stereo")
            return TrackedFrame(index, self.pose.copy(), "init", feats, depth, none, none, timer=timer)

        if local_map.world_correction is not None:
            self.pose = rigid(local_map.world_correction @ self.pose)  # the velocity is relative: unchanged
        T_pred = self.pose @ self.velocity
        # Seeded per frame: each frame's RANSAC is reproducible whatever ran before it in the process; seed 0 gives
        # OpenCV's own sample sequence (motion.ransac_order).
        seed = 0 if self.params.seed == 0 else (int(self.params.seed), int(index))
        ids, feat_idx, search, predicted = self._associate(T_pred, feats, local_map, timer)
        n_matches = len(ids)
        est, depth = self._estimate_motion(T_pred, ids, feat_idx, feats, local_map.points, fut_depth, timer, seed)
        tp = self.params.tracking
        n_inl = 0 if est is None else int(est.inliers.sum())
        if (tp.descriptor_fallback and search != "brute"
                and n_inl < max(self.params.motion.min_inliers, tp.fallback_below_inliers)):
            # The motion model was wrong (a turn, a jump in speed, frames dropped): the projections found too
            # few true matches. Match the local map by descriptor alone, as ORB-SLAM tracks its reference
            # keyframe when the motion model fails, and estimate again from those matches; the estimate with
            # more inliers is kept.
            rows, fi_b = match_brute_force(local_map.points.desc[local_map.ids], feats, tp)
            timer.lap("track")
            est_b, depth = self._estimate_motion(T_pred, local_map.ids[rows], fi_b, feats, local_map.points,
                                                 fut_depth, timer, seed)
            if est_b is not None and int(est_b.inliers.sum()) > n_inl:
                est, ids, feat_idx, search, n_matches = est_b, local_map.ids[rows], fi_b, "brute", len(rows)
                # A pose far from the prediction is a jump back to a mapped place or a restart, not a velocity
                # to extrapolate: the next frame then starts from rest, as the first one does. Near it, the step
                # is the motion the prediction missed (the first frames, a turn, a jump in speed).
                self._restart_motion = self._is_jump(T_pred, est.pose)
        if est is not None and tp.second_pass_radius > 0:
            est, ids, feat_idx = self._second_pass(est, ids, feat_idx, feats, depth, local_map, timer,
                                                   tp.second_pass_radius)
        elif est is not None and tp.research_after_miss:
            # Search again only where the prediction was off: the estimate moved the local map's projections by
            # more than research_shift_px (90th percentile), or the narrow search had already failed.
            est, ids, feat_idx = self._second_pass(est, ids, feat_idx, feats, depth, local_map, timer,
                                                   tp.search_radius, None if search != "narrow" else predicted,
                                                   tp.research_shift_px)
        if est is None or est.inliers.sum() < self.params.motion.min_inliers:
            self.n_lost += 1
            return TrackedFrame(index, T_pred, "lost", feats, depth, none, none, None, n_matches,
                                0 if est is None else int(est.inliers.sum()), search, timer)
        return TrackedFrame(index, est.pose, "ok", feats, depth, ids[est.inliers], feat_idx[est.inliers],
                            est.hessian, n_matches, int(est.inliers.sum()), search, timer)

    def _is_jump(self, T_pred: np.ndarray, pose: np.ndarray) -> bool:
        """Whether T_w_c `pose` lies beyond tracking.restart_jump_m (m) or restart_jump_deg from the prediction."""
        tp = self.params.tracking
        rel = se3_inverse(T_pred) @ pose
        return bool(np.linalg.norm(rel[:3, 3]) > tp.restart_jump_m
                    or np.degrees(rotation_angle(rel[:3, :3])) > tp.restart_jump_deg)

    def follow(self, update: MotionUpdate | None) -> None:
        """Advance the motion model to the frame's pose after local mapping (None: the map's first frame)."""
        if update is None:
            return
        last = self.pose if update.previous is None else update.previous.move(self.pose)
        self.velocity = se3_inverse(last) @ update.step_pose
        if update.velocity_scale is not None:
            self.velocity[:3, 3] *= update.velocity_scale
        if self._restart_motion:
            self.velocity = np.eye(4)
            self._restart_motion = False
        self.pose = update.pose

    # ---------------------------------------------------------------- association
    def _associate(self, T_pred: np.ndarray, feats: Features, local_map: LocalMap, timer: StageTimer
                   ) -> tuple[np.ndarray, np.ndarray, str, Projection]:
        """Map-point ids and feature indices matched in the new image, which search found them, and the local
        map's projection at T_pred."""
        tp, fp = self.params.tracking, self.params.features
        pts, local = local_map.points, local_map.ids
        proj = project_points(pts.pos[local], T_pred, self.camera, pts.ref_distance[local], pts.octave[local],
                              fp.scale_factor, fp.n_levels)
        vis = local[proj.in_view]
        pts.count_visible(vis)
        uv, octv = proj.uv[proj.in_view], proj.octave[proj.in_view]
        rows, fi = match_by_projection(uv, octv, pts.desc[vis], pts.angle[vis], feats, tp.search_radius,
                                       self.scales, tp)
        search = "narrow"
        if len(rows) < tp.min_matches_narrow:
            rows, fi = match_by_projection(uv, octv, pts.desc[vis], pts.angle[vis], feats, tp.wide_radius,
                                           self.scales, tp, k=32)
            search = "wide"
            if len(rows) < tp.min_matches_wide:
                rows, fi = match_brute_force(pts.desc[local], feats, tp)
                timer.lap("track")
                return local[rows], fi, "brute", proj
        timer.lap("track")
        return vis[rows], fi, search, proj

    # ---------------------------------------------------------------- motion
    def _measurements(self, feats: Features, depth: StereoDepth, fi: np.ndarray, pos: np.ndarray | None = None,
                      pose: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Stereo measurements (M, 3), stereo flags (M,) and pixel sigmas (M,) of features `fi` (matched to map
        points at world positions `pos` (M, 3) m, seen from T_w_c `pose`, for stereo.far_by_point_depth)."""
        meas = np.column_stack([feats.uv[fi], depth.u_right[fi]])
        # Far points constrain the rotation only: their disparity (u_right) is not used.
        if self.params.stereo.far_by_point_depth and pos is not None and pose is not None:
            stereo = depth.valid[fi] & ~point_is_far(pos, pose, self.camera, self.params.stereo)
        else:
            stereo = depth.valid[fi] & ~depth.far[fi]
        sigma = self.params.motion.pixel_sigma * self.scales[feats.octave[fi]]
        return meas, stereo, sigma

    def _match_stereo(self, feats: Features, fut_right: Future, left: np.ndarray, right: np.ndarray,
                      disparity_offset: float, per_u: float = 0.0) -> StereoDepth:
        """Stereo depths of the left features once the right image's stage is ready (worker thread)."""
        right_part = fut_right.result()
        if isinstance(right_part, CoarseDisparity):
            depth = match_stereo_block(feats, right_part, left, right, self.camera, self.params.stereo)
        else:
            depth = match_stereo(feats, right_part, left, right, self.camera, self.params.stereo, self.scales)
        per_level = self.params.stereo.disparity_per_level_px
        delta = disparity_offset if per_level == 0.0 else disparity_offset + per_level * feats.octave
        return correct_depth(depth, delta, self.camera, self.params.stereo, per_u)

    def _estimate_motion(
        self, T_pred: np.ndarray, ids: np.ndarray, fi: np.ndarray, feats: Features, pts: Any, fut_depth: Future,
        timer: StageTimer, seed: int | tuple[int, int] = 0,
    ) -> tuple[PoseEstimate | None, StereoDepth]:
        """PnP RANSAC on the matches (its sample order drawn from `seed`, motion.ransac_order), then (with the
        stereo depths, awaited here) the robust stereo refinement; the estimate is None when RANSAC fails."""
        mp = self.params.motion
        pos = pts.pos[ids]
        T0, inl = pnp_ransac(pos, feats.uv[fi], self.camera, T_pred, mp, seed)
        timer.lap("ransac")
        depth = fut_depth.result()
        timer.lap("stereo")
        if T0 is None or inl.sum() < mp.min_inliers:
            timer.lap("refine")
            return None, depth
        meas, stereo, sigma = self._measurements(feats, depth, fi, pos, T0)
        est = refine_pose(T0, pos, meas, stereo, sigma, self.params.stereo.disparity_sigma_px, self.camera, mp,
                          pts.covariance(ids), inl)
        timer.lap("refine")
        return est, depth

    def _second_pass(
        self, est: PoseEstimate, ids: np.ndarray, fi: np.ndarray, feats: Features, depth: StereoDepth,
        local_map: LocalMap, timer: StageTimer, radius: float, predicted: Projection | None = None,
        min_shift_px: float = 0.0,
    ) -> tuple[PoseEstimate, np.ndarray, np.ndarray]:
        """ORB-SLAM's "track local map": with the refined pose, search the local map again within `radius` px
        (level 0) of the projections (more, and more exact, associations), then refine once more from that pose.
        Given the local map's projection at the predicted pose, only if the estimate moved the projections by more
        than min_shift_px (90th percentile of the points in view)."""
        tp, fp, mp = self.params.tracking, self.params.features, self.params.motion
        pts, local = local_map.points, local_map.ids
        proj = project_points(pts.pos[local], est.pose, self.camera, pts.ref_distance[local], pts.octave[local],
                              fp.scale_factor, fp.n_levels)
        vis = local[proj.in_view]
        if predicted is not None:
            shift = np.linalg.norm(predicted.uv[proj.in_view] - proj.uv[proj.in_view], axis=1)
            shift = shift[np.isfinite(shift)]
            if len(shift) == 0 or np.percentile(shift, 90) <= min_shift_px:
                timer.lap("track")
                return est, ids, fi
        rows, f2 = match_by_projection(proj.uv[proj.in_view], proj.octave[proj.in_view], pts.desc[vis],
                                       pts.angle[vis], feats, radius, self.scales, tp)
        timer.lap("track")
        if len(rows) < mp.min_inliers:
            return est, ids, fi
        ids2, fi2 = vis[rows], f2
        meas, stereo, sigma = self._measurements(feats, depth, fi2, pts.pos[ids2], est.pose)
        est2 = refine_pose(est.pose, pts.pos[ids2], meas, stereo, sigma, self.params.stereo.disparity_sigma_px,
                           self.camera, mp, pts.covariance(ids2))
        timer.lap("refine")
        if est2.inliers.sum() < est.inliers.sum():
            return est, ids, fi
        return est2, ids2, fi2

    def close(self) -> None:
        """Stop the worker threads (extractions not started are dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._stereo_pool.shutdown(wait=True)
