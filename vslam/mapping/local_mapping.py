"""Local mapping: what a tracked frame does to the map. Keyframe decision and insertion, the windowed bundle
adjustment of the newest keyframes (prepared at keyframe k, solved while frame k+1 is tracked, applied at one fixed
point of frame k+1), and the disparity offset's self-calibration from keyframe windows."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse
from vslam.mapping.bundle_jobs import BundleJob, apply_bundle, prepare_bundle
from vslam.mapping.bundle_worker import BundleWorker
from vslam.mapping.covisibility import Covisibility
from vslam.mapping.disparity_noise import DisparityNoise, debiased_bundle_points
from vslam.mapping.disparity_prior import bundle_posterior_factor
from vslam.mapping.disparity_offset import DisparityOffset
from vslam.mapping.keyframes import compact_map, insert_keyframe, need_keyframe
from vslam.mapping.local_ba import BundleResult, solve_bundle
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints
from vslam.mapping.world_correction import move_map
from vslam.params import FrontendParams
from vslam.tracking.features import pyramid_scales
from vslam.tracking.tracker import KeyframeCorrection, LocalMap, MotionUpdate, TrackedFrame


@dataclass
class FrameResult:
    """Outcome of one frame: pose T_w_c, status ('init', 'ok' or 'lost'), match counts, keyframe flag (and the
    keyframe, e.g. for loop detection), the refinement Hessian (6x6, [rot, trans]), per-stage times in ms, and
    what the motion model follows (None for the map's first frame)."""

    index: int
    pose: np.ndarray
    status: str
    n_features: int = 0
    n_stereo: int = 0
    n_matches: int = 0
    n_inliers: int = 0
    search: str = ""
    is_keyframe: bool = False
    keyframe: Keyframe | None = None  # the keyframe made from this frame (features, depths, map-point ids)
    hessian: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    motion: MotionUpdate | None = None


class LocalMapping:
    """The map of keyframes and points a Tracker tracks against; call `process` once per tracked frame."""

    def __init__(self, camera: StereoCamera, params: FrontendParams | None = None):
        self.camera = camera
        self.params = params or FrontendParams()
        self.scales = pyramid_scales(self.params.features)
        self.points = MapPoints()
        self.log = KeyframeLog()
        self.covisibility = Covisibility(self.log, self.points, self.params.map)
        self.frames_since_kf = 0
        # The windowed bundle adjustment of keyframe k is solved while frame k+1 is tracked (in a child process,
        # map.ba_process, which a thread of this one waits for), and is applied at one fixed point of frame k+1
        # (after its motion estimate, before its keyframe decision), so runs stay deterministic whatever the timing.
        mp = self.params.map
        self._ba_pool = ThreadPoolExecutor(max_workers=1) if mp.ba_async else None
        self.bundle_worker = BundleWorker(mp.ba_nice) if mp.ba_async and mp.ba_process else None
        self._ba_pending: tuple[BundleJob, Future] | None = None
        # Self-calibration of a constant stereo disparity offset: tracking corrects every frame's depths by it,
        # keyframe windows re-estimate it at the end of process().
        self.offset = DisparityOffset(camera, self.scales, self.params.disparity_offset, self.params.stereo,
                                      self.params.motion.pixel_sigma)
        # The rig's disparity noise, read from the windowed BA's residuals (map.point_depth_debias_measured).
        self.disparity_noise = DisparityNoise(self.params.stereo.disparity_sigma_px)
        self._world_correction: np.ndarray | None = None  # W the map moved by since the last local_map()
        # The map-point renumbering of the last process() call's compaction (new id per old id, -1: dropped), or
        # None: for consumers that hold map-point ids across frames (the EKF beside the graph).
        self.last_remap: np.ndarray | None = None

    # ---------------------------------------------------------------- what tracking reads
    def local_map(self) -> LocalMap:
        """The map-point ids the next frame searches, the point arrays and the disparity offset to apply."""
        if not self.log.keyframes:
            return LocalMap(self.points, np.zeros(0, np.int64), self.offset.delta, empty=True,
                            disparity_per_u=self.offset.per_u)
        W, self._world_correction = self._world_correction, None
        return LocalMap(self.points, self.covisibility.local_map_ids(), self.offset.delta, world_correction=W,
                        disparity_per_u=self.offset.per_u)

    @property
    def reference_keyframe(self) -> Keyframe:
        """The keyframe the last frame shares most map points with (the newest one without map reuse)."""
        return self.covisibility.reference_keyframe

    def connected_keyframes(self, kf: Keyframe) -> np.ndarray:
        """Ids of the keyframes that observed map points keyframe `kf` tracked (its covisible keyframes)."""
        return self.covisibility.connected_keyframes(kf)

    # ---------------------------------------------------------------- per frame
    def process(self, t: TrackedFrame) -> FrameResult:
        """Map bookkeeping of a tracked frame: pending bundle adjustment, keyframe decision and insertion, the next
        bundle adjustment, the disparity offset; returns the frame's outcome with its final pose."""
        timer = t.timer
        self.last_remap = None
        res = FrameResult(t.index, t.pose, t.status, len(t.features), int(t.depth.valid.sum()), t.n_matches,
                          t.n_inliers, t.search, hessian=t.hessian)
        if t.status == "init":
            res.is_keyframe = True
            res.keyframe = self._insert_keyframe(t, t.pose)
            self.offset.observe(res.keyframe)  # the first keyframe opens the first estimation window
            timer.lap("map")
            res.timings = timer.ms
            return res
        pose, previous = t.pose, None
        if self._ba_pending is not None:
            previous = self._finish_bundle()
            if previous is not None:
                pose = previous.move(pose)
            res.pose = pose
            timer.lap("ba")
        # Map bookkeeping: found counters, keyframe decision, new points, culling.
        inl_ids, depth = t.inlier_ids, t.depth
        self.points.count_found(inl_ids)
        self.frames_since_kf += 1
        close = depth.valid & ~depth.far
        n_close_tracked = int(close[t.inlier_feat].sum())
        self.covisibility.update(inl_ids, t.index)
        if need_keyframe(self.log, self.points, self.covisibility, self.params, self.frames_since_kf, pose,
                         len(inl_ids), n_close_tracked, int(close.sum()) - n_close_tracked, res.status):
            res.is_keyframe = True
            res.keyframe = self._insert_keyframe(t, pose)
            mapp = self.params.map
            if mapp.ba_keyframes >= 2 and res.status == "ok" and len(self.log.keyframes) % max(1, mapp.ba_every) == 0:
                timer.lap("map")
                job = prepare_bundle(self.log, self.points, self.params, self.scales, self.camera.baseline)
                if job is not None and self._ba_pool is not None:
                    self._ba_pending = (job, self._ba_pool.submit(self._run_bundle, job))
                elif job is not None:
                    self._solve_bundle(job)
                    pose = self.log.keyframes[-1].pose.copy()  # the adjusted pose of this keyframe
                    res.pose = pose
                timer.lap("ba")
        timer.lap("map")
        res.motion = MotionUpdate(pose, pose, previous)
        if res.is_keyframe and self.offset.observe(self.log.keyframes[-1], res.status != "lost"):
            res.motion.velocity_scale = self._adopt_disparity_offset()
            res.pose = res.motion.pose = self.log.keyframes[-1].pose.copy()
        timer.lap("map")
        res.timings = timer.ms
        return res

    def _insert_keyframe(self, t: TrackedFrame, pose: np.ndarray) -> Keyframe:
        """Make frame `t` a keyframe at T_w_c `pose`; compact the map every 50 keyframes."""
        mp = self.params.map
        sigma = self.disparity_noise.sigma_px if mp.point_depth_debias_measured or mp.depth_posterior else None
        kf = insert_keyframe(self.log, self.points, self.camera, self.params, self.scales, t.index, pose,
                             t.features, t.depth, t.inlier_ids, t.inlier_feat, t.hessian, sigma)
        if kf.id % 50 == 49:
            self.last_remap = compact_map(self.log, self.points, self.params, kf.id)
            self.offset.remap_points(self.last_remap)
        self.frames_since_kf = 0
        return kf

    def _adopt_disparity_offset(self) -> float | None:
        """A new disparity offset was adopted at this keyframe: apply the pending bundle adjustment (it was computed
        with the old depths), let the estimator correct the window's poses, stored depths and map points; returns
        the scale of the motion model's translation (like the last keyframe step's), None when unchanged."""
        if self._ba_pending is not None:
            self._finish_bundle()
        kfs = self.log.keyframes
        before = se3_inverse(kfs[-2].pose) @ kfs[-1].pose if len(kfs) > 1 else None
        self.offset.rebase(self.log, self.points)
        if before is not None:
            after = se3_inverse(kfs[-2].pose) @ kfs[-1].pose
            n = np.linalg.norm(before[:3, 3])
            if n > 1e-9:
                return float(np.linalg.norm(after[:3, 3]) / n)
        return None

    def adopt_loop_correction(self, target: Callable[[Keyframe], np.ndarray], reference_id: int,
                              loop_keyframes: np.ndarray) -> dict[int, np.ndarray]:
        """Move the map into the loop-corrected world: a pending bundle adjustment is applied first, then every
        keyframe takes target(kf) (its corrected T_w_c) and every point moves with its creating keyframe; the next
        frame's tracking follows keyframe `reference_id` (the last frame's reference) and also searches the points
        of `loop_keyframes` (the older ends of the loops, and their neighbours). Returns C_k per keyframe id."""
        W = np.eye(4)
        if self._ba_pending is not None:
            moved = self._finish_bundle()
            if moved is not None:
                W = moved.new @ se3_inverse(moved.old)
        corrections = move_map(self.log, self.points, target)
        W = corrections[reference_id] @ W
        self._world_correction = W if self._world_correction is None else W @ self._world_correction
        self.covisibility.add_hint(np.asarray(loop_keyframes, np.int64))
        return corrections

    # ---------------------------------------------------------------- bundle adjustment schedule
    def _run_bundle(self, job: BundleJob) -> BundleResult:
        """Solve a prepared bundle adjustment (reads only the job: safe in the local-mapping thread), in the
        worker process when there is one."""
        mp = self.params.map
        if self.bundle_worker is not None:
            return self.bundle_worker.solve(job.problem, self.camera, mp.ba_iterations, mp.ba_min_gain)
        return solve_bundle(job.problem, self.camera, iterations=mp.ba_iterations, min_gain=mp.ba_min_gain)

    def _solve_bundle(self, job: BundleJob) -> None:
        """Solve a prepared bundle adjustment and apply it when it lowered the cost."""
        res = self._run_bundle(job)
        if res.cost_after < res.cost_before:
            self._apply_bundle(job, res)

    def _finish_bundle(self) -> KeyframeCorrection | None:
        """Wait for the pending bundle adjustment and apply it; returns how its newest keyframe moved (the poses
        tracked since then follow it), None when it did not lower the cost."""
        job, fut = self._ba_pending
        self._ba_pending = None
        res = fut.result()
        if not res.cost_after < res.cost_before:
            return None
        newest = job.window[-1]
        old = newest.pose
        self._apply_bundle(job, res)
        return KeyframeCorrection(old, newest.pose)

    def _apply_bundle(self, job: BundleJob, res: BundleResult) -> None:
        """Write a bundle adjustment back; measure the disparity noise from its residuals and debias its points'
        depths (map.point_depth_debias_measured, map.ba_point_debias)."""
        mp, p = self.params.map, job.problem
        measured = mp.point_depth_debias_measured or mp.depth_posterior
        if measured:
            use = p.stereo & res.inliers & (np.broadcast_to(p.sigma_d, p.stereo.shape)
                                            <= self.params.stereo.disparity_sigma_px)
            self.disparity_noise.observe(p.kf[use], p.pt[use], p.meas[use], res.poses, res.points, self.camera)
        if mp.depth_posterior or mp.ba_point_debias > 0:
            ratio2 = (self.disparity_noise.sigma_px / self.params.stereo.disparity_sigma_px) ** 2 if measured else 1.0
            newest = res.poses[len(job.window) - 1]
            k = (bundle_posterior_factor(res.points, newest, [kf.stereo for kf in job.window], self.camera,
                                         mp.depth_posterior_bandwidth) if mp.depth_posterior else mp.ba_point_debias)
            res.points[:] = debiased_bundle_points(res.points, res.point_info, newest[:3, 3], k, ratio2)
        apply_bundle(job, res, self.points)

    def close(self) -> None:
        """Apply a pending bundle adjustment and stop the bundle adjustment's thread and process."""
        if self._ba_pending is not None:
            self._finish_bundle()
        if self._ba_pool is not None:
            self._ba_pool.shutdown(wait=True)
        if self.bundle_worker is not None:
            self.bundle_worker.close()
