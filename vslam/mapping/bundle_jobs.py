"""The windowed bundle adjustment's job: gathered from the newest keyframes and the map (copies, so it can be
solved elsewhere while tracking goes on), and its result written back to keyframes and map points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.geometry.batched_3x3 import condition_number_spd_3x3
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
    feat: np.ndarray
    point_ids: np.ndarray


def prepare_bundle(log: KeyframeLog, points: MapPoints, params: FrontendParams, scales: np.ndarray
                   ) -> BundleJob | None:
    """The bundle-adjustment problem of the newest keyframes (oldest fixed) and the points seen by at least two
    of them (None when there are too few)."""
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
        sigma[sel] = params.motion.pixel_sigma * scales[kf.features.octave[f]]
    # Far points' disparities enter with a wider sigma (or not at all, as in tracking, with a factor of 0).
    sigma_d = np.full(len(pid), params.stereo.disparity_sigma_px)
    if mp.ba_far_disparity_factor > 0:
        sigma_d[far] *= mp.ba_far_disparity_factor
    else:
        stereo &= ~far
    fixed = np.zeros(len(window), bool)
    fixed[0] = True
    prob = BundleProblem(kf_slot, pt_slot, meas, stereo, sigma, sigma_d,
                         np.array([kf.pose for kf in window]), pts.pos[uniq].copy(), fixed)
    return BundleJob(prob, window, kf_slot, feat, uniq)


def apply_bundle(job: BundleJob, res: BundleResult, points: MapPoints) -> None:
    """Write the adjusted keyframe poses and points back and drop outlier observations."""
    pts = points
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
