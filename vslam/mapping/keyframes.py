"""Keyframe policy and insertion: when a tracked frame becomes a keyframe, what it adds to the map (new stereo
points, fused observations), the culling of points and the compaction that keeps long runs bounded."""

from __future__ import annotations

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse, se3_log
from vslam.mapping.covisibility import Covisibility, earlier_pass
from vslam.mapping.disparity_prior import posterior_debias_factor
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints, stereo_point_covariance
from vslam.params import FrontendParams, MapParams
from vslam.tracking.features import Features
from vslam.tracking.stereo_matching import StereoDepth


def need_keyframe(log: KeyframeLog, points: MapPoints, covisibility: Covisibility, params: FrontendParams,
                  frames_since_kf: int, pose: np.ndarray, n_tracked: int, n_close_tracked: int,
                  n_close_untracked: int, status: str) -> bool:
    """ORB-SLAM-like keyframe rule: tracked points below a share of the reference keyframe's well-observed
    points, too few tracked close points while many close ones are untracked, many frames or large motion
    since the reference, or a lost frame (to re-seed the map)."""
    mp = params.map
    if mp.reuse_map and status != "lost" and covisibility.covered_by_old_keyframe(pose):
        return False  # the map already has this view: track it, do not add to it
    ref = log.keyframes[-1]
    old = covisibility.nearest_old_keyframe(pose) if mp.reuse_map and mp.revisit_keyframe_rule else None
    if old is not None and status != "lost":
        # Revisiting a mapped place: tracked share and motion are judged against the nearest keyframe of the
        # earlier pass, as if it were the newest (the metres since the newest keyframe say nothing here); the
        # frame-count rule still adds a keyframe every keyframe_max_frames frames.
        ref = old
    ref_ids = ref.observations().point_ids  # kept measurements of an earlier pass's keyframe
    ref_ids = ref_ids[ref_ids >= 0]
    ref_count = int(np.sum(points.alive[ref_ids] & (points.n_obs[ref_ids] >= 2)))
    if ref_count == 0:
        ref_count = len(ref_ids)
    rel = se3_inverse(ref.pose) @ pose
    xi = se3_log(rel)
    return (
        status == "lost"
        or frames_since_kf >= mp.keyframe_max_frames
        or n_tracked < mp.keyframe_tracked_ratio * ref_count
        or n_tracked < mp.keyframe_min_tracked
        or (n_close_tracked < mp.keyframe_close_tracked and n_close_untracked > mp.keyframe_close_untracked)
        or np.linalg.norm(rel[:3, 3]) > mp.keyframe_translation
        or np.degrees(np.linalg.norm(xi[:3])) > mp.keyframe_rotation_deg
    )


def _debiased(disparity: np.ndarray, octave_scale: np.ndarray, params: FrontendParams,
              sigma_px: float | None = None, sample: np.ndarray | None = None) -> np.ndarray:
    """Disparities (N,) px with map.point_depth_debias k sigma^2 / d added (sigma: the measured disparity sigma
    `sigma_px` when given, else the model's disparity sigma, times the features' octave scale (N,) when
    map.point_depth_debias_octave is on), so fx b / d is not biased far by the disparity noise. With
    map.depth_posterior, k is each point's Tweedie factor among the keyframe's measured disparities `sample` (the
    posterior mean of the disparity, mapping/disparity_prior.py); without a sample, none is added."""
    if params.map.depth_posterior:
        if sample is None or len(disparity) == 0:
            return disparity
        k = posterior_debias_factor(disparity, sample, params.map.depth_posterior_bandwidth)
    else:
        k = params.map.point_depth_debias
        if k <= 0.0:
            return disparity
    if sigma_px is not None:
        s = sigma_px
    elif params.map.point_depth_debias_octave:
        s = params.stereo.disparity_sigma_px * octave_scale
    else:
        s = params.stereo.disparity_sigma_px
    step = k * s * s / np.maximum(disparity, 1e-6)
    if params.map.depth_posterior:
        # The expansion holds for sigma << d; a disparity within a few sigma of 0 has no depth to speak of, and an
        # unbounded step would make it negative.
        step = np.clip(step, -0.25 * disparity, 0.25 * disparity)
    return disparity + step


def recent_disparities(log: KeyframeLog, depth: StereoDepth, n: int) -> np.ndarray:
    """The measured disparities (px) of `depth` (a new keyframe's) and of the newest n - 1 keyframes of `log` that
    still hold theirs: the sample of the scene's disparity density (map.depth_posterior)."""
    parts = [depth.disparity[depth.valid]]
    for kf in log.keyframes[-max(0, n - 1):] if n > 1 else []:
        parts.append(kf.stereo.disparity[kf.stereo.valid])
    return np.concatenate(parts)


def insert_keyframe(
    log: KeyframeLog, points: MapPoints, camera: StereoCamera, params: FrontendParams, scales: np.ndarray,
    index: int, pose: np.ndarray, feats: Features, depth: StereoDepth, ids: np.ndarray, fi: np.ndarray,
    hessian: np.ndarray | None, disparity_sigma_px: float | None = None,
) -> Keyframe:
    """Insert a keyframe of frame `index` at T_w_c `pose`: update the tracked points `ids` (seen as features `fi`),
    fuse their new stereo positions, add new points, link it to the previous keyframe, cull; returns it.
    `disparity_sigma_px`: the measured disparity noise the depth debias uses (None: the model's)."""
    mp, pts = params.map, points
    kf_id = len(log.keyframes)
    point_ids = np.full(len(feats), -1, np.int64)
    point_ids[fi] = ids
    R, t = pose[:3, :3], pose[:3, 3]
    octave_scale = scales[feats.octave]
    sig_px = params.motion.pixel_sigma * octave_scale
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
                d = _debiased(depth.disparity[f], octave_scale[f], params, disparity_sigma_px)
                sd = np.full(len(f), params.stereo.disparity_sigma_px)
                Xc, Cc = stereo_point_covariance(camera, feats.uv[f], d, sig_px[f], sd)
                if mp.fuse_at_prior_depth:
                    # The new view's covariance propagated at the point's current depth, not at its own noisy
                    # disparity: a weight that grows with d^4 favours the views whose noise made them near, a
                    # bias of about -2 sigma^2 / d^2 (tests/test_mapping_disparity_noise.py).
                    z_prior = X_c[s, 2]
                    d_prior = np.where(z_prior > 0, camera.bf / np.maximum(z_prior, 1e-9), d)
                    Cc = stereo_point_covariance(camera, feats.uv[f], d_prior, sig_px[f], sd)[1]
                pts.fuse(ids[s], Xc @ R.T + t, R @ Cc @ R.T)
    # New points from stereo features not yet in the map, closest first.
    new = np.flatnonzero(depth.valid & (point_ids < 0))
    new = new[np.argsort(depth.depth[new], kind="stable")][: mp.max_new_points]
    if len(new):
        d = _debiased(depth.disparity[new], octave_scale[new], params, disparity_sigma_px,
                      recent_disparities(log, depth, mp.ba_keyframes) if mp.depth_posterior else None)
        Xc, Cc = stereo_point_covariance(camera, feats.uv[new], d, sig_px[new],
                                         np.full(len(new), params.stereo.disparity_sigma_px))
        new_ids = pts.add(Xc @ R.T + t, R @ Cc @ R.T, feats.desc[new], feats.angle[new], feats.octave[new],
                          np.linalg.norm(Xc, axis=1), depth.far[new], kf_id)
        point_ids[new] = new_ids
    kf = Keyframe(kf_id, index, pose.copy(), feats, depth, point_ids)
    if log.keyframes:
        prev = log.keyframes[-1]
        # A lost frame has no refinement Hessian: a weak information says so to the back-end.
        info = hessian if hessian is not None else np.eye(6) * 1e-6
        log.edges.append((prev.id, kf_id, info))
        old = _covisible_old_keyframe(log, points, ids, kf_id, index, mp)
        if old is not None and hessian is not None:
            log.covisibility_edges.append((old, kf_id, info))
    log.keyframes.append(kf)
    # Only the newest keyframes' features are read again (keyframe rule, bundle adjustment window).
    keep = max(2, mp.ba_keyframes)
    if len(log.keyframes) > keep:
        log.keyframes[-keep - 1].release_observations()
    pts.cull(kf_id, mp.cull_min_found_ratio, mp.cull_after_keyframes)
    return kf


def _covisible_old_keyframe(log: KeyframeLog, points: MapPoints, ids: np.ndarray, kf_id: int, frame_index: int,
                            mp: MapParams) -> int | None:
    """The keyframe of an earlier pass (covisibility.earlier_pass) that observed most of the tracked points `ids`
    of new keyframe kf_id (frame `frame_index`), if at least map.covisibility_edge_min_points (0: never); the newest
    among equals."""
    if mp.covisibility_edge_min_points <= 0 or kf_id == 0 or len(ids) == 0:
        return None
    counts = points.observer_counts(ids, kf_id + 1)[:kf_id]
    seen = np.flatnonzero(counts >= mp.covisibility_edge_min_points)  # the few candidates, not every keyframe
    frames = np.array([log.keyframes[int(k)].frame_index for k in seen], dtype=np.int64)
    seen = seen[earlier_pass(seen, frames, kf_id, frame_index, mp)]
    if len(seen) == 0:
        return None
    best = counts[seen].max()
    return int(seen[counts[seen] == best][-1])


def compact_map(log: KeyframeLog, points: MapPoints, params: FrontendParams, newest_kf: int) -> np.ndarray:
    """Drop culled points (and, without map.reuse_map, points no keyframe of the local map sees any more), so
    memory and per-frame scans stay bounded by the area mapped; returns the new id of each old point id (-1:
    dropped)."""
    pts, window = points, params.map.local_keyframes
    keep = pts.alive[: pts.n].copy()
    if not params.map.reuse_map:
        keep &= pts.last_kf[: pts.n] > newest_kf - window
    new_id = pts.compact(keep)
    for kf in log.keyframes[-max(2, params.map.ba_keyframes):]:
        has = kf.point_ids >= 0
        kf.point_ids[has] = new_id[kf.point_ids[has]]
    for kf in log.keyframes:
        if kf.kept is not None:
            kf.kept.remap(new_id)
    return new_id
