"""Moving the map into the loop-corrected world: after a loop closure's pose-graph optimisation, every keyframe
takes its corrected pose and every map point moves rigidly with the keyframe that created it, so that a place seen
again after a loop is tracked against the points mapped there before (ORB-SLAM's loop correction, without point
fusion). Poses are T_w_c; a keyframe's correction is C_k = T_w_k,corrected · T_w_k^-1 (a left multiplication)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from vslam.geometry.se3 import se3_inverse
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints


def move_map(log: KeyframeLog, points: MapPoints, target: Callable[[Keyframe], np.ndarray]) -> dict[int, np.ndarray]:
    """Set every keyframe's pose to target(kf) (its corrected T_w_c) and move every map point (position m,
    information 1/m^2) by its creating keyframe's correction; returns C_k (4x4) per keyframe id."""
    corrections: dict[int, np.ndarray] = {}
    R_all = np.zeros((len(log.keyframes), 3, 3))
    t_all = np.zeros((len(log.keyframes), 3))
    for kf in log.keyframes:
        new = np.asarray(target(kf), np.float64)
        C = new @ se3_inverse(kf.pose)
        corrections[kf.id] = C
        R_all[kf.id], t_all[kf.id] = C[:3, :3], C[:3, 3]
        kf.pose = new.copy()
    n = points.n
    if n:
        k = np.clip(points.first_kf[:n], 0, len(log.keyframes) - 1)
        R, t = R_all[k], t_all[k]
        points.pos[:n] = np.einsum("nij,nj->ni", R, points.pos[:n]) + t
        points.info[:n] = R @ points.info[:n] @ np.swapaxes(R, 1, 2)
    return corrections
