"""Absolute and relative pose errors (APE, RPE) on associated pose arrays, as evo's metrics module defines them.

All functions take poses T_w_c of shape (N, 4, 4), index-associated (pose i of gt belongs to pose i of est).
"""

from __future__ import annotations

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.se3 import se3_inverse

DELTA_UNITS = ("frames", "m")


def rotation_angles_rad(R: np.ndarray) -> np.ndarray:
    """Rotation angles (N,) in radians of rotation matrices (N, 3, 3), as evo's so3_log_angle computes them."""
    # evo goes through scipy's quaternion conversion; arccos((tr R - 1)/2) would lose ~1e-8 rad near 0,
    # a relative error of 1e-4 on the typical 1e-4 rad frame-to-frame errors.
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    if len(R) == 0:
        return np.zeros(0)
    from scipy.spatial.transform import Rotation  # here: scipy.spatial is not loaded by runs without ground truth

    return np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=1)


def ape_translation(gt_poses: np.ndarray, est_poses: np.ndarray) -> np.ndarray:
    """Position errors (N,) in metres: ||t_est - t_gt|| per pose, est already aligned to the gt world."""
    return np.linalg.norm(est_poses[:, :3, 3] - gt_poses[:, :3, 3], axis=1)


def ape_rotation_deg(gt_poses: np.ndarray, est_poses: np.ndarray) -> np.ndarray:
    """Rotation errors (N,) in degrees: angle of R_est^T R_gt per pose (evo's APE rotation_angle_deg)."""
    R_err = np.swapaxes(est_poses[:, :3, :3], 1, 2) @ gt_poses[:, :3, :3]
    return np.rad2deg(rotation_angles_rad(R_err))


def step_lengths(positions: np.ndarray) -> np.ndarray:
    """Distances (N-1,) in metres between consecutive positions (N, 3)."""
    return np.linalg.norm(positions[:-1] - positions[1:], axis=1)


def pairs_by_index(n: int, delta: int, all_pairs: bool = False) -> np.ndarray:
    """Index pairs (M, 2) a fixed number of frames apart: (0,d), (d,2d), ... or every (i, i+d) with all_pairs."""
    if delta < 1:
        raise VslamError(f"RPE delta must be at least 1 frame, got {delta}")
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return np.column_stack([i, i + delta])
    ids = np.arange(0, n, delta)
    return np.column_stack([ids[:-1], ids[1:]])


def _consecutive_path_ids(path: np.ndarray, steps: np.ndarray, delta: float) -> list[int]:
    """Pair ends 0 = i0 < i1 < ...: each the first pose whose running path since the previous end reaches delta."""
    n = len(path)
    idx = np.arange(n)
    # For every possible start, the first j with path[j] - path[start] >= delta, all at once.
    nxt = np.maximum(np.searchsorted(path, path + delta, side="left"), idx + 1)
    below = np.where(nxt - 1 > idx, path[np.minimum(nxt - 1, n - 1)] - path - delta, -np.inf)
    above = np.where(nxt < n, path[np.minimum(nxt, n - 1)] - path - delta, np.inf)
    # path differences differ from evo's running float sum by rounding only; where that could decide, sum exactly.
    tol = 1e-9 * max(1.0, float(path[-1]))
    sure = ((below < -tol) & (above > tol)).tolist()
    nxt_list = nxt.tolist()
    ids, s = [0], 0
    while True:
        j = nxt_list[s] if sure[s] else _first_reaching_exactly(steps, s, delta)
        if j >= n:
            return ids
        ids.append(j)
        s = j


def _first_reaching_exactly(steps: np.ndarray, start: int, delta: float) -> int:
    """First j > start whose step-by-step running sum of path from start is >= delta (len(steps) + 1 if none)."""
    hit = np.nonzero(np.cumsum(steps[start:]) >= delta)[0]
    return start + 1 + int(hit[0]) if len(hit) else len(steps) + 1


def pairs_by_path(
    positions: np.ndarray,
    delta: float,
    all_pairs: bool = False,
    rel_tol: float = 0.1,
    include_first: bool = True,
) -> np.ndarray:
    """Index pairs (M, 2) about delta metres of travelled path apart, as evo's filters.filter_pairs_by_path.

    Consecutive mode: a new pair end each time the running path since the previous end reaches delta; the first
    pair starts at pose 0 (include_first, evo today) or at the first such end (evo's older releases, which made the
    result files in evo's test data). all_pairs: for every i the j > i whose path distance is closest to delta,
    kept when within rel_tol * delta of it.
    """
    if delta <= 0:
        raise VslamError(f"RPE delta must be positive, got {delta} m")
    positions = np.asarray(positions, dtype=np.float64)
    n = len(positions)
    if n < 2:
        return np.zeros((0, 2), dtype=int)
    steps = step_lengths(positions)
    path = np.concatenate([[0.0], np.cumsum(steps)])
    if all_pairs:
        return _all_pairs_by_path(path, delta, delta * rel_tol)
    ids = _consecutive_path_ids(path, steps, delta)
    if not include_first:
        ids = ids[1:]
    ids_arr = np.asarray(ids, dtype=int)
    return np.column_stack([ids_arr[:-1], ids_arr[1:]])


def _all_pairs_by_path(path: np.ndarray, delta: float, tol: float) -> np.ndarray:
    """For every start i the first j > i minimising |path[j] - path[i] - delta| (evo's argmin), if within tol."""
    n = len(path)
    i = np.arange(n - 1)
    k = np.searchsorted(path, path[i] + delta, side="left")
    # Candidates around the crossing (rounding may move it by one); each replaced by the first index of its run of
    # equal path values, because argmin returns the first of equal minima.
    cand = np.clip(k[:, None] + np.arange(-2, 2)[None, :], i[:, None] + 1, n - 1)
    cand = np.maximum(np.searchsorted(path, path[cand], side="left"), i[:, None] + 1)
    err = np.abs((path[cand] - path[i][:, None]) - delta)
    best_err = err.min(axis=1)
    best = np.where(err == best_err[:, None], cand, n).min(axis=1)
    keep = best_err <= tol
    return np.column_stack([i[keep], best[keep]])


def rpe_pairs(
    poses: np.ndarray,
    delta: float = 1,
    delta_unit: str = "frames",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
    include_first: bool = True,
) -> np.ndarray:
    """RPE index pairs (M, 2) chosen on the given poses (the estimate's, as evo does by default)."""
    if delta_unit == "frames":
        if float(delta) != int(delta):
            raise VslamError(f"an RPE delta in frames must be a whole number, got {delta}")
        pairs = pairs_by_index(len(poses), int(delta), all_pairs)
    elif delta_unit == "m":
        pairs = pairs_by_path(poses[:, :3, 3], float(delta), all_pairs, rel_tol, include_first)
    else:
        raise VslamError(f"unknown RPE delta unit {delta_unit!r}; use one of {', '.join(DELTA_UNITS)}")
    if len(pairs) == 0:
        raise VslamError(
            f"RPE delta {delta} {delta_unit} gives no pose pairs on this trajectory ({len(poses)} poses); "
            "use a smaller --delta"
        )
    return pairs


def relative_errors(gt_poses: np.ndarray, est_poses: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Relative error poses E (M, 4, 4) = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), Q ground truth, P estimate."""
    i, j = pairs[:, 0], pairs[:, 1]
    Q_rel = se3_inverse(gt_poses[i]) @ gt_poses[j]
    P_rel = se3_inverse(est_poses[i]) @ est_poses[j]
    return se3_inverse(Q_rel) @ P_rel


def rpe_translation_rotation(
    gt_poses: np.ndarray, est_poses: np.ndarray, pairs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """RPE per pair: translation ||t(E)|| in metres (M,) and rotation angle of E in degrees (M,)."""
    E = relative_errors(gt_poses, est_poses, pairs)
    return np.linalg.norm(E[:, :3, 3], axis=1), np.rad2deg(rotation_angles_rad(E[:, :3, :3]))
