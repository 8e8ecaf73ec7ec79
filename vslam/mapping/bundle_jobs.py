"""The windowed bundle adjustment's job: gathered from the newest keyframes and the map (copies, so it can be
solved elsewhere while tracking goes on), and its result written back to keyframes and map points."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vslam.geometry.batched_3x3 import condition_number_spd_3x3
from vslam.geometry.int_sets import unique_ints, unique_ints_inverse
from vslam.geometry.se3 import se3_inverse
from vslam.mapping.local_ba import BundleProblem, BundleResult
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints
from vslam.params import FrontendParams


@dataclass
class BundleJob:
    """A prepared bundle adjustment: the problem, its keyframes, and per observation the keyframe slot and
    feature index; the map-point id of each point slot."""

    problem: BundleProblem
    window: list[Keyframe]
    kf_slot: np.ndarray
    feat: np.ndarray  # window slots: feature index; fixed slots: index into the keyframe's kept observations
    point_ids: np.ndarray
    fixed_kfs: list[Keyframe] = field(default_factory=list)  # older observers held fixed (slots after the window)


def prepare_bundle(log: KeyframeLog, points: MapPoints, params: FrontendParams, scales: np.ndarray,
                   baseline: float = 0.0) -> BundleJob | None:
    """The bundle-adjustment problem of the newest keyframes (oldest fixed) and the points seen by at least two
    of them (None when there are too few); `baseline` (m) for stereo.far_by_point_depth (0: far as measured)."""
    mp, pts = params.map, points
    window = log.keyframes[-mp.ba_keyframes:]
    kf_slot, pid, feat = [], [], []
    for slot, kf in enumerate(window):  # a handful of keyframes; each gathered vectorised
        f = np.flatnonzero(kf.point_ids >= 0)
        f = f[pts.alive[kf.point_ids[f]]]
        kf_slot.append(np.full(len(f), slot))
        pid.append(kf.point_ids[f])
        feat.append(f)
    kf_slot, pid, feat = np.concatenate(kf_slot), np.concatenate(pid), np.concatenate(feat)
    n_window_obs = len(pid)
    fixed_kfs = fixed_observers(log, points, window, pid, mp.ba_fixed_keyframes)
    in_window = np.zeros(pts.n, bool)
    in_window[pid[:n_window_obs]] = True
    for j, kf in enumerate(fixed_kfs):  # their measurements of the window's points
        o = kf.kept
        i = np.flatnonzero((o.point_ids >= 0) & in_window[np.maximum(o.point_ids, 0)])
        kf_slot = np.r_[kf_slot, np.full(len(i), len(window) + j)]
        pid = np.r_[pid, o.point_ids[i]]
        feat = np.r_[feat, i]
    counts = np.bincount(pid, minlength=pts.n)
    keep = counts[pid] >= 2
    cand = unique_ints(pid[keep])
    if len(cand) > mp.ba_max_points:
        # Keep the points seen by most keyframes of the window; among equals, the oldest (longest tracked).
        order = np.lexsort((cand, -counts[cand]))
        chosen = np.zeros(pts.n, bool)
        chosen[cand[order[: mp.ba_max_points]]] = True
        keep &= chosen[pid]
    if keep.sum() < 20:
        return None
    kf_slot, pid, feat = kf_slot[keep], pid[keep], feat[keep]
    uniq, pt_slot = unique_ints_inverse(pid)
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
        sigma[sel] = params.motion.pixel_sigma * scales[kf.features.octave[f]]
    for j, kf in enumerate(fixed_kfs):
        sel = np.flatnonzero(kf_slot == len(window) + j)
        i, o = feat[sel], kf.kept
        meas[sel] = np.column_stack([o.uv[i], o.u_right[i]])
        stereo[sel] = o.stereo[i]
        far[sel] = o.far[i]
        sigma[sel] = params.motion.pixel_sigma * scales[o.octave[i]]
    if params.stereo.far_by_point_depth and baseline > 0:
        # Far by the point's own depth in each observing keyframe, not by the measured disparity.
        poses = np.stack([kf.pose for kf in window] + [kf.pose for kf in fixed_kfs])[kf_slot]
        z = np.einsum("nj,nj->n", points.pos[pid] - poses[:, :3, 3], poses[:, :3, 2])
        far = z > params.stereo.far_baselines * baseline
    # Far points' disparities enter with a wider sigma (or not at all, as in tracking, with a factor of 0).
    sigma_d = np.full(len(pid), params.stereo.disparity_sigma_px)
    if mp.ba_far_disparity_factor > 0:
        sigma_d[far] *= mp.ba_far_disparity_factor
    else:
        stereo &= ~far
    fixed = np.zeros(len(window) + len(fixed_kfs), bool)
    fixed[0] = True
    fixed[len(window):] = True
    prob = BundleProblem(kf_slot, pt_slot, meas, stereo, sigma, sigma_d,
                         np.array([kf.pose for kf in window + fixed_kfs]), pts.pos[uniq].copy(), fixed)
    return BundleJob(prob, window, kf_slot, feat, uniq, fixed_kfs)


def fixed_observers(log: KeyframeLog, points: MapPoints, window: list[Keyframe], window_pids: np.ndarray,
                    n_fixed: int) -> list[Keyframe]:
    """Up to n_fixed keyframes outside the window that observed most of its points `window_pids` (among each
    point's creating keyframe and its last MapPoints.OBSERVERS observers; newer first on ties), with their
    measurements kept."""
    if n_fixed <= 0 or len(window_pids) == 0:
        return []
    pts = points
    wp = unique_ints(window_pids)
    obs = np.column_stack([pts.kf_obs[wp], pts.first_kf[wp]]).astype(np.int64)
    n_kf = len(log.keyframes)
    in_window = np.zeros(n_kf + 1, bool)
    in_window[[kf.id for kf in window]] = True
    ok = (obs >= 0) & ~in_window[np.where(obs >= 0, obs, n_kf)]
    pairs = unique_ints(np.repeat(np.arange(len(wp)), obs.shape[1])[ok.ravel()] * (n_kf + 1) + obs.ravel()[ok.ravel()])
    counts = np.bincount(pairs % (n_kf + 1), minlength=n_kf)
    order = np.lexsort((-np.arange(n_kf), -counts))
    chosen = [int(k) for k in order[:n_fixed] if counts[k] > 0 and log.keyframes[int(k)].kept is not None]
    return [log.keyframes[k] for k in chosen]


def apply_bundle(job: BundleJob, res: BundleResult, points: MapPoints) -> None:
    """Write the adjusted keyframe poses and points back and drop outlier observations."""
    pts = points
    # Points only one window keyframe has seen are not in the adjustment (they need two views): they move rigidly
    # with it, so they stay where its new pose and its stereo measurement put them. Points are appended in keyframe
    # order (first_kf ascends with the id), so the window's own points are one id range, found without a scan of
    # the whole map.
    a, b = pts.id_range(min(kf.id for kf in job.window), max(kf.id for kf in job.window))
    first = pts.first_kf[:b]
    single = a + np.flatnonzero(pts.alive[a:b] & (first[a:b] == pts.last_kf[a:b]))
    for slot, kf in enumerate(job.window):
        C = res.poses[slot] @ se3_inverse(kf.pose)
        own = single[first[single] == kf.id]
        if len(own):
            pts.pos[own] = pts.pos[own] @ C[:3, :3].T + C[:3, 3]
            pts.info[own] = C[:3, :3] @ pts.info[own] @ C[:3, :3].T
        kf.pose = res.poses[slot]
        bad = (job.kf_slot == slot) & ~res.inliers
        kf.point_ids[job.feat[bad]] = -1
    for j, kf in enumerate(job.fixed_kfs):  # held fixed: only their outlier observations go
        bad = (job.kf_slot == len(job.window) + j) & ~res.inliers
        kf.kept.point_ids[job.feat[bad]] = -1
    alive = pts.alive[job.point_ids]
    pts.pos[job.point_ids[alive]] = res.points[alive]
    well = alive & (condition_number_spd_3x3(res.point_info) < 1e12)
    pts.info[job.point_ids[well]] = res.point_info[well]
