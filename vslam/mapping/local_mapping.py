"""The per-frame stereo front-end: features, stereo depth, map-point tracking, PnP RANSAC, refinement, keyframes."""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vslam.geometry.batched_3x3 import condition_number_spd_3x3
from vslam.mapping.bundle_worker import BundleWorker
from vslam.mapping.disparity_offset import DisparityOffset
from vslam.tracking.features import Features, OrbExtractor
from vslam.mapping.local_ba import BundleProblem, BundleResult, solve_bundle
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints, stereo_point_covariance
from vslam.tracking.motion import PoseEstimate, pnp_ransac, refine_pose
from vslam.params import FrontendParams
from vslam.tracking.stereo_matching import StereoDepth, match_stereo
from vslam.tracking.association import match_brute_force, match_by_projection, project_points
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse, se3_log
from vslam.geometry.so3 import project_to_so3

# "ba": the windowed bundle adjustment at keyframes.
STAGES = ("orb", "stereo", "track", "ransac", "refine", "map", "ba")


@dataclass
class FrameResult:
    """Outcome of one frame: pose T_w_c, status ('init', 'ok' or 'lost'), match counts, keyframe flag (and the
    keyframe, e.g. for loop detection), the refinement Hessian (6x6, [rot, trans]) and per-stage times in ms."""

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


def _rigid(T: np.ndarray) -> np.ndarray:
    """T (4, 4) with its rotation projected back onto SO(3): poses re-expressed through a keyframe whose rotation
    carries rounding would otherwise pass the error on, doubling it at every bundle adjustment."""
    out = T.copy()
    out[:3, :3] = project_to_so3(T[:3, :3])
    return out


class _Timer:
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
class _BundleJob:
    """A prepared bundle adjustment: the problem, its keyframes, and per observation the keyframe slot and
    feature index; the map-point id of each point slot."""

    problem: BundleProblem
    window: list[Keyframe]
    kf_slot: np.ndarray
    feat: np.ndarray
    point_ids: np.ndarray


class StereoOdometry:
    """Stereo visual odometry against a local map of keyframe points; call `process` once per stereo pair."""

    def __init__(self, camera: StereoCamera, params: FrontendParams | None = None):
        self.camera = camera
        self.params = params or FrontendParams()
        self.extractor = OrbExtractor(self.params.features)
        self.scales = self.extractor.scales
        self.points = MapPoints()
        self.log = KeyframeLog()
        self.pose = np.eye(4)  # last T_w_c
        self.velocity = np.eye(4)  # T_{k-1}^-1 T_k of the last step
        self.frames_since_kf = 0
        self.n_lost = 0
        # Covisibility of the last tracked frame (map.reuse_map): the keyframes that observed most of its inliers
        # (the local map of the next frame) and among them the reference keyframe (the most).
        self.covisible = np.zeros(0, np.int64)
        self.reference_id = 0
        self._pool = ThreadPoolExecutor(max_workers=1)
        # Local mapping: the windowed bundle adjustment of keyframe k is solved while frame k+1 is tracked (in a
        # child process, map.ba_process, which a thread of this one waits for), and is applied at one fixed point
        # of frame k+1 (after its motion estimate, before its keyframe decision), so runs stay deterministic
        # whatever the timing.
        mp = self.params.map
        self._ba_pool = ThreadPoolExecutor(max_workers=1) if mp.ba_async else None
        self.bundle_worker = BundleWorker(mp.ba_nice) if mp.ba_async and mp.ba_process else None
        self._ba_pending: tuple[_BundleJob, Future] | None = None
        # Self-calibration of a constant stereo disparity offset: corrects every frame's depths (worker thread) and
        # re-estimates from keyframe windows at the end of process().
        self.offset = DisparityOffset(camera, self.scales, self.params.disparity_offset, self.params.stereo,
                                      self.params.motion.pixel_sigma)

    # ---------------------------------------------------------------- per frame
    def process(self, index: int, left: np.ndarray, right: np.ndarray) -> FrameResult:
        """Estimate T_w_c of stereo pair `index` (uint8 rectified left/right images)."""
        timer = _Timer()
        # The right image is extracted in a worker thread (OpenCV releases the GIL, so both cores work), which then
        # matches the stereo pair while this thread tracks the map in the left image: tracking and PnP RANSAC need
        # only left features, the refinement waits for the depths. "orb" times the left extraction, "stereo" the
        # wait for the worker (right extraction and stereo matching beyond what overlapped).
        fut_r = self._pool.submit(self.extractor.extract, right)
        feats = self.extractor.extract(left)
        timer.lap("orb")
        fut_depth = self._pool.submit(self._match_stereo, feats, fut_r, left, right)
        if not self.log.keyframes:
            depth = fut_depth.result()
            timer.lap("stereo")
            res = FrameResult(index, self.pose.copy(), "init", len(feats), int(depth.valid.sum()))
            self._make_keyframe(index, self.pose, feats, depth, np.zeros(0, np.int64), np.zeros(0, np.int64), None)
            res.is_keyframe = True
            res.keyframe = self.log.keyframes[-1]
            self.offset.observe(res.keyframe)  # the first keyframe opens the first estimation window
            timer.lap("map")
            res.timings = timer.ms
            return res

        T_pred = self.pose @ self.velocity
        # Seeded per frame: each frame's RANSAC is reproducible whatever ran before it in the process.
        cv2.setRNGSeed(int(self.params.seed) * 1_000_003 + index)
        ids, feat_idx, search = self._associate(T_pred, feats, timer)
        est, depth = self._estimate_motion(T_pred, ids, feat_idx, feats, fut_depth, timer)
        res = FrameResult(index, T_pred, "ok", len(feats), int(depth.valid.sum()), len(ids), search=search)
        if est is not None and self.params.tracking.second_pass_radius > 0:
            est, ids, feat_idx = self._second_pass(est, ids, feat_idx, feats, depth, timer)
        mp = self.params.motion
        if est is None or est.inliers.sum() < mp.min_inliers:
            res.status = "lost"
            res.n_inliers = 0 if est is None else int(est.inliers.sum())
            pose = T_pred
            inl_ids, inl_feat = np.zeros(0, np.int64), np.zeros(0, np.int64)
            self.n_lost += 1
        else:
            res.n_inliers = int(est.inliers.sum())
            res.hessian = est.hessian
            pose = est.pose
            inl_ids, inl_feat = ids[est.inliers], feat_idx[est.inliers]
        res.pose = pose

        if self._ba_pending is not None:
            pose = self._finish_bundle(pose)
            res.pose = pose
            timer.lap("ba")
        # Map bookkeeping: found counters, keyframe decision, new points, culling.
        self.points.n_found[inl_ids] += 1
        self.frames_since_kf += 1
        close = depth.valid & ~depth.far
        n_close_tracked = int(close[inl_feat].sum())
        self._update_covisibility(inl_ids)
        if self._need_keyframe(pose, len(inl_ids), n_close_tracked, int(close.sum()) - n_close_tracked, res.status):
            self._make_keyframe(index, pose, feats, depth, inl_ids, inl_feat, res.hessian)
            res.is_keyframe = True
            res.keyframe = self.log.keyframes[-1]
            mapp = self.params.map
            n_kf = len(self.log.keyframes)
            if mapp.ba_keyframes >= 2 and res.status == "ok" and n_kf % max(1, mapp.ba_every) == 0:
                timer.lap("map")
                job = self._prepare_bundle()
                if job is not None and self._ba_pool is not None:
                    self._ba_pending = (job, self._ba_pool.submit(self._run_bundle, job))
                elif job is not None:
                    self._solve_bundle(job)
                    pose = self.log.keyframes[-1].pose.copy()  # the adjusted pose of this keyframe
                    res.pose = pose
                timer.lap("ba")
        timer.lap("map")

        self.velocity = se3_inverse(self.pose) @ pose
        self.pose = pose
        if res.is_keyframe and self.offset.observe(self.log.keyframes[-1], res.status != "lost"):
            self._adopt_disparity_offset(res)
        timer.lap("map")
        res.timings = timer.ms
        return res

    def _adopt_disparity_offset(self, res: FrameResult) -> None:
        """A new disparity offset was adopted at this keyframe: apply the pending bundle adjustment (it was computed
        with the old depths), let the estimator correct the window's poses, stored depths and map points, and follow
        with the current pose and the motion model (translation rescaled like the last keyframe step)."""
        if self._ba_pending is not None:
            self.pose = self._finish_bundle(self.pose)
        kfs = self.log.keyframes
        before = se3_inverse(kfs[-2].pose) @ kfs[-1].pose if len(kfs) > 1 else None
        self.offset.rebase(self.log, self.points)
        if before is not None:
            after = se3_inverse(kfs[-2].pose) @ kfs[-1].pose
            n = np.linalg.norm(before[:3, 3])
            if n > 1e-9:
                self.velocity[:3, 3] *= np.linalg.norm(after[:3, 3]) / n
        self.pose = kfs[-1].pose.copy()
        res.pose = self.pose.copy()

    # ---------------------------------------------------------------- local map
    @property
    def reference_keyframe(self) -> Keyframe:
        """The keyframe the last frame shares most map points with (the newest one without map reuse)."""
        if not self.params.map.reuse_map:
            return self.log.keyframes[-1]
        return self.log.keyframes[min(self.reference_id, len(self.log.keyframes) - 1)]

    def _local_map(self) -> np.ndarray:
        """Map-point ids to search in a new frame: those observed by the last frame's covisible keyframes, the
        reference's neighbours and the newest keyframes (map.reuse_map), else those seen by the last N keyframes."""
        mp = self.params.map
        newest = self.log.keyframes[-1].id
        if not mp.reuse_map:
            return self.points.local_ids(newest, mp.local_keyframes)
        n_kf = len(self.log.keyframes)
        r = self.reference_id
        kfs = np.concatenate([self.covisible, np.arange(max(0, r - 2), min(n_kf, r + 3)),
                              np.arange(max(0, newest - 2), newest + 1)])
        return self.points.observed_by(kfs, n_kf)

    def _update_covisibility(self, inlier_ids: np.ndarray) -> None:
        """Covisible keyframes (the local map's) and the reference keyframe from a tracked frame's inlier points."""
        if len(inlier_ids) == 0 or not self.params.map.reuse_map:
            return
        counts = self.points.observer_counts(inlier_ids, len(self.log.keyframes))
        order = np.argsort(-counts, kind="stable")[: self.params.map.local_keyframes]
        self.covisible = order[counts[order] > 0]
        if len(self.covisible):
            best = counts[self.covisible[0]]
            self.reference_id = int(np.flatnonzero(counts == best)[-1])  # the newest among equals

    def connected_keyframes(self, kf: Keyframe) -> np.ndarray:
        """Ids of the keyframes that observed map points keyframe `kf` tracked (its covisible keyframes)."""
        ids = kf.point_ids[kf.point_ids >= 0]
        obs = np.unique(self.points.kf_obs[ids])
        return obs[(obs >= 0) & (obs != kf.id)]

    def _covered_by_old_keyframe(self, pose: np.ndarray) -> bool:
        """Map reuse: a keyframe of an earlier pass (not among the newest local_keyframes), covisible with this
        frame, lies within map.redundant_translation m and map.redundant_rotation_deg of pose T_w_c."""
        mp = self.params.map
        old = self.covisible[self.covisible < len(self.log.keyframes) - mp.local_keyframes]
        for k in old:
            rel = se3_inverse(self.log.keyframes[int(k)].pose) @ pose
            if (np.linalg.norm(rel[:3, 3]) < mp.redundant_translation
                    and np.degrees(np.linalg.norm(se3_log(rel)[:3])) < mp.redundant_rotation_deg):
                return True
        return False

    # ---------------------------------------------------------------- association
    def _associate(self, T_pred: np.ndarray, feats: Features, timer: _Timer) -> tuple[np.ndarray, np.ndarray, str]:
        """Map-point ids and feature indices matched in the new image, and which search found them."""
        tp, fp = self.params.tracking, self.params.features
        pts = self.points
        local = self._local_map()
        proj = project_points(pts.pos[local], T_pred, self.camera, pts.ref_distance[local], pts.octave[local],
                              fp.scale_factor, fp.n_levels)
        vis = local[proj.in_view]
        pts.n_visible[vis] += 1
        uv, octv = proj.uv[proj.in_view], proj.octave[proj.in_view]
        tree = cKDTree(feats.uv) if len(feats) else None
        rows, fi = match_by_projection(uv, octv, pts.desc[vis], pts.angle[vis], feats, tp.search_radius,
                                       self.scales, tp, tree)
        search = "narrow"
        if len(rows) < tp.min_matches_narrow:
            rows, fi = match_by_projection(uv, octv, pts.desc[vis], pts.angle[vis], feats, tp.wide_radius,
                                           self.scales, tp, tree, k=32)
            search = "wide"
            if len(rows) < tp.min_matches_wide:
                rows, fi = match_brute_force(pts.desc[local], feats, tp)
                timer.lap("track")
                return local[rows], fi, "brute"
        timer.lap("track")
        return vis[rows], fi, search

    # ---------------------------------------------------------------- motion
    def _measurements(self, feats: Features, depth: StereoDepth, fi: np.ndarray) -> tuple[np.ndarray, ...]:
        """Stereo measurements (M, 3), stereo flags (M,) and pixel sigmas (M,) of features `fi`."""
        meas = np.column_stack([feats.uv[fi], depth.u_right[fi]])
        # Far points constrain the rotation only: their disparity (u_right) is not used.
        stereo = depth.valid[fi] & ~depth.far[fi]
        sigma = self.params.motion.pixel_sigma * self.scales[feats.octave[fi]]
        return meas, stereo, sigma

    def _match_stereo(self, feats: Features, fut_right: Future, left: np.ndarray, right: np.ndarray) -> StereoDepth:
        """Stereo depths of the left features once the right image's features are ready (worker thread)."""
        depth = match_stereo(feats, fut_right.result(), left, right, self.camera, self.params.stereo, self.scales)
        return self.offset.correct(depth)

    def _estimate_motion(
        self, T_pred: np.ndarray, ids: np.ndarray, fi: np.ndarray, feats: Features, fut_depth: Future,
        timer: _Timer,
    ) -> tuple[PoseEstimate | None, StereoDepth]:
        """PnP RANSAC on the matches, then (with the stereo depths, awaited here) the robust stereo refinement;
        the estimate is None when RANSAC fails."""
        mp = self.params.motion
        pos = self.points.pos[ids]
        T0, inl = pnp_ransac(pos, feats.uv[fi], self.camera, T_pred, mp)
        timer.lap("ransac")
        depth = fut_depth.result()
        timer.lap("stereo")
        if T0 is None or inl.sum() < mp.min_inliers:
            timer.lap("refine")
            return None, depth
        meas, stereo, sigma = self._measurements(feats, depth, fi)
        est = refine_pose(T0, pos, meas, stereo, sigma, self.params.stereo.disparity_sigma_px, self.camera, mp,
                          self.points.covariance(ids), inl)
        timer.lap("refine")
        return est, depth

    def _second_pass(
        self, est: PoseEstimate, ids: np.ndarray, fi: np.ndarray, feats: Features, depth: StereoDepth, timer: _Timer
    ) -> tuple[PoseEstimate, np.ndarray, np.ndarray]:
        """ORB-SLAM's "track local map": with the refined pose, search the local map again in a narrow window
        (more, and more exact, associations), then refine once more from that pose."""
        tp, fp, mp = self.params.tracking, self.params.features, self.params.motion
        pts = self.points
        local = self._local_map()
        proj = project_points(pts.pos[local], est.pose, self.camera, pts.ref_distance[local], pts.octave[local],
                              fp.scale_factor, fp.n_levels)
        vis = local[proj.in_view]
        rows, f2 = match_by_projection(proj.uv[proj.in_view], proj.octave[proj.in_view], pts.desc[vis],
                                       pts.angle[vis], feats, tp.second_pass_radius, self.scales, tp)
        timer.lap("track")
        if len(rows) < mp.min_inliers:
            return est, ids, fi
        ids2, fi2 = vis[rows], f2
        meas, stereo, sigma = self._measurements(feats, depth, fi2)
        est2 = refine_pose(est.pose, pts.pos[ids2], meas, stereo, sigma, self.params.stereo.disparity_sigma_px,
                           self.camera, mp, pts.covariance(ids2))
        timer.lap("refine")
        if est2.inliers.sum() < est.inliers.sum():
            return est, ids, fi
        return est2, ids2, fi2

    # ---------------------------------------------------------------- keyframes
    def _need_keyframe(self, pose: np.ndarray, n_tracked: int, n_close_tracked: int, n_close_untracked: int,
                       status: str) -> bool:
        """ORB-SLAM-like keyframe rule: tracked points below a share of the reference keyframe's well-observed
        points, too few tracked close points while many close ones are untracked, many frames or large motion
        since the reference, or a lost frame (to re-seed the map)."""
        mp = self.params.map
        if mp.reuse_map and status != "lost" and self._covered_by_old_keyframe(pose):
            return False  # the map already has this view: track it, do not add to it
        ref = self.log.keyframes[-1]
        ref_ids = ref.point_ids[ref.point_ids >= 0]
        ref_count = int(np.sum(self.points.alive[ref_ids] & (self.points.n_obs[ref_ids] >= 2)))
        if ref_count == 0:
            ref_count = len(ref_ids)
        rel = se3_inverse(ref.pose) @ pose
        xi = se3_log(rel)
        return (
            status == "lost"
            or self.frames_since_kf >= mp.keyframe_max_frames
            or n_tracked < mp.keyframe_tracked_ratio * ref_count
            or n_tracked < mp.keyframe_min_tracked
            or (n_close_tracked < mp.keyframe_close_tracked and n_close_untracked > mp.keyframe_close_untracked)
            or np.linalg.norm(rel[:3, 3]) > mp.keyframe_translation
            or np.degrees(np.linalg.norm(xi[:3])) > mp.keyframe_rotation_deg
        )

    def _make_keyframe(
        self, index: int, pose: np.ndarray, feats: Features, depth: StereoDepth, ids: np.ndarray, fi: np.ndarray,
        hessian: np.ndarray | None,
    ) -> None:
        """Insert a keyframe: update tracked points, fuse their new stereo positions, add new points, cull."""
        mp, pts = self.params.map, self.points
        kf_id = len(self.log.keyframes)
        point_ids = np.full(len(feats), -1, np.int64)
        point_ids[fi] = ids
        R, t = pose[:3, :3], pose[:3, 3]
        sig_px = self.params.motion.pixel_sigma * self.scales[feats.octave]
        # Tracked points: new observation, descriptor/angle/scale of the newest view.
        if len(ids):
            pts.observe(ids, kf_id)
            pts.desc[ids] = feats.desc[fi]
            pts.angle[ids] = feats.angle[fi]
            pts.octave[ids] = feats.octave[fi]
            X_c = (pts.pos[ids] - t) @ R
            pts.ref_distance[ids] = np.linalg.norm(X_c, axis=1)
            if mp.fuse_observations:
                s = depth.valid[fi]
                if s.any():
                    f = fi[s]
                    Xc, Cc = stereo_point_covariance(self.camera, feats.uv[f], depth.disparity[f], sig_px[f],
                                                     np.full(len(f), self.params.stereo.disparity_sigma_px))
                    pts.fuse(ids[s], Xc @ R.T + t, R @ Cc @ R.T)
        # New points from stereo features not yet in the map, closest first.
        new = np.flatnonzero(depth.valid & (point_ids < 0))
        new = new[np.argsort(depth.depth[new], kind="stable")][: mp.max_new_points]
        if len(new):
            Xc, Cc = stereo_point_covariance(self.camera, feats.uv[new], depth.disparity[new], sig_px[new],
                                             np.full(len(new), self.params.stereo.disparity_sigma_px))
            new_ids = pts.add(Xc @ R.T + t, R @ Cc @ R.T, feats.desc[new], feats.angle[new], feats.octave[new],
                              np.linalg.norm(Xc, axis=1), depth.far[new], kf_id)
            point_ids[new] = new_ids
        kf = Keyframe(kf_id, index, pose.copy(), feats, depth, point_ids)
        if self.log.keyframes:
            prev = self.log.keyframes[-1]
            # A lost frame has no refinement Hessian: a weak information says so to the back-end.
            info = hessian if hessian is not None else np.eye(6) * 1e-6
            self.log.edges.append((prev.id, kf_id, info))
        self.log.keyframes.append(kf)
        # Only the newest keyframes' features are read again (keyframe rule, bundle adjustment window).
        keep = max(2, mp.ba_keyframes)
        if len(self.log.keyframes) > keep:
            self.log.keyframes[-keep - 1].release_observations()
        pts.cull(kf_id, mp.cull_min_found_ratio, mp.cull_after_keyframes)
        if kf_id % 50 == 49:
            self._compact_map(kf_id)
        self.frames_since_kf = 0

    def _compact_map(self, newest_kf: int) -> None:
        """Drop culled points and points no keyframe of the local map sees any more (nothing reads them again: loop
        closure keeps its own keyframe features), so memory and per-frame scans stay bounded on long runs."""
        pts, window = self.points, self.params.map.local_keyframes
        keep = pts.alive[: pts.n].copy()
        if not self.params.map.reuse_map:
            keep &= pts.last_kf[: pts.n] > newest_kf - window
        new_id = pts.compact(keep)
        for kf in self.log.keyframes[-max(2, self.params.map.ba_keyframes):]:
            has = kf.point_ids >= 0
            kf.point_ids[has] = new_id[kf.point_ids[has]]
        self.offset.remap_points(new_id)

    def _prepare_bundle(self) -> "_BundleJob | None":
        """The bundle-adjustment problem of the newest keyframes (oldest fixed) and the points seen by at least two
        of them (None when there are too few)."""
        mp, pts = self.params.map, self.points
        window = self.log.keyframes[-mp.ba_keyframes:]
        kf_slot, pid, feat = [], [], []
        for slot, kf in enumerate(window):  # a handful of keyframes; each gathered vectorised
            f = np.flatnonzero(kf.point_ids >= 0)
            f = f[pts.alive[kf.point_ids[f]]]
            kf_slot.append(np.full(len(f), slot))
            pid.append(kf.point_ids[f])
            feat.append(f)
        kf_slot, pid, feat = np.concatenate(kf_slot), np.concatenate(pid), np.concatenate(feat)
        counts = np.bincount(pid, minlength=pts.n)
        keep = counts[pid] >= 2
        cand = np.unique(pid[keep])
        if len(cand) > mp.ba_max_points:
            # Keep the points seen by most keyframes of the window; among equals, the oldest (longest tracked).
            order = np.lexsort((cand, -counts[cand]))
            chosen = np.zeros(pts.n, bool)
            chosen[cand[order[: mp.ba_max_points]]] = True
            keep &= chosen[pid]
        if keep.sum() < 20:
            return None
        kf_slot, pid, feat = kf_slot[keep], pid[keep], feat[keep]
        uniq, pt_slot = np.unique(pid, return_inverse=True)
        meas = np.zeros((len(pid), 3))
        stereo = np.zeros(len(pid), bool)
        far = np.zeros(len(pid), bool)
        sigma = np.zeros(len(pid))
        for slot, kf in enumerate(window):
            sel = np.flatnonzero(kf_slot == slot)
            f = feat[sel]
            meas[sel] = np.column_stack([kf.features.uv[f], kf.stereo.u_right[f]])
            stereo[sel] = kf.stereo.valid[f]
            far[sel] = kf.stereo.far[f]
            sigma[sel] = self.params.motion.pixel_sigma * self.scales[kf.features.octave[f]]
        # Far points' disparities enter with a wider sigma (or not at all, as in tracking, with a factor of 0).
        sigma_d = np.full(len(pid), self.params.stereo.disparity_sigma_px)
        if mp.ba_far_disparity_factor > 0:
            sigma_d[far] *= mp.ba_far_disparity_factor
        else:
            stereo &= ~far
        fixed = np.zeros(len(window), bool)
        fixed[0] = True
        prob = BundleProblem(kf_slot, pt_slot, meas, stereo, sigma, sigma_d,
                             np.array([kf.pose for kf in window]), pts.pos[uniq].copy(), fixed)
        return _BundleJob(prob, window, kf_slot, feat, uniq)

    def _run_bundle(self, job: "_BundleJob") -> BundleResult:
        """Solve a prepared bundle adjustment (reads only the job: safe in the local-mapping thread), in the
        worker process when there is one."""
        mp = self.params.map
        if self.bundle_worker is not None:
            return self.bundle_worker.solve(job.problem, self.camera, mp.ba_iterations, mp.ba_min_gain)
        return solve_bundle(job.problem, self.camera, iterations=mp.ba_iterations, min_gain=mp.ba_min_gain)

    def _solve_bundle(self, job: "_BundleJob") -> None:
        """Solve a prepared bundle adjustment and apply it when it lowered the cost."""
        res = self._run_bundle(job)
        if res.cost_after < res.cost_before:
            self._apply_bundle(job, res)

    def _finish_bundle(self, pose: np.ndarray) -> np.ndarray:
        """Wait for the pending bundle adjustment, apply it, and move the poses tracked since its newest keyframe
        (the last pose, the given current pose T_w_c) with that keyframe's correction; returns the moved pose."""
        job, fut = self._ba_pending
        self._ba_pending = None
        res = fut.result()
        if not res.cost_after < res.cost_before:
            return pose
        newest = job.window[-1]
        # Relative to the keyframe (composing a world correction C = T_new T_old^-1 onto poses again and again
        # would compound the rounding of R^-1 = R^T).
        last_rel = se3_inverse(newest.pose) @ self.pose
        rel = se3_inverse(newest.pose) @ pose
        self._apply_bundle(job, res)
        self.pose = _rigid(newest.pose @ last_rel)
        return _rigid(newest.pose @ rel)

    def _apply_bundle(self, job: "_BundleJob", res: BundleResult) -> None:
        """Write the adjusted keyframe poses and points back and drop outlier observations."""
        pts = self.points
        sl = slice(0, pts.n)
        for slot, kf in enumerate(job.window):
            # Points only this keyframe has seen are not in the adjustment (they need two views): they move
            # rigidly with it, so they stay where its new pose and its stereo measurement put them.
            C = res.poses[slot] @ se3_inverse(kf.pose)
            own = np.flatnonzero(pts.alive[sl] & (pts.first_kf[sl] == kf.id) & (pts.last_kf[sl] == kf.id))
            if len(own):
                pts.pos[own] = pts.pos[own] @ C[:3, :3].T + C[:3, 3]
                pts.info[own] = C[:3, :3] @ pts.info[own] @ C[:3, :3].T
            kf.pose = res.poses[slot]
            bad = (job.kf_slot == slot) & ~res.inliers
            kf.point_ids[job.feat[bad]] = -1
        alive = pts.alive[job.point_ids]
        pts.pos[job.point_ids[alive]] = res.points[alive]
        well = alive & (condition_number_spd_3x3(res.point_info) < 1e12)
        pts.info[job.point_ids[well]] = res.point_info[well]

    def close(self) -> None:
        """Apply a pending bundle adjustment and stop the worker threads."""
        if self._ba_pending is not None:
            self._finish_bundle(self.pose)
        self._pool.shutdown(wait=True)
        if self._ba_pool is not None:
            self._ba_pool.shutdown(wait=True)
        if self.bundle_worker is not None:
            self.bundle_worker.close()
