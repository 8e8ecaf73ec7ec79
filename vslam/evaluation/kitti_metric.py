"""The KITTI odometry metric, reproducing the devkit's evaluate_odometry.cpp (including its float32 arithmetic).

Segments start every 10th frame and end at the first frame whose ground-truth path length from the start exceeds
100, 200, ..., 800 m. Per segment: E = (P_i^-1 P_j)^-1 (Q_i^-1 Q_j) with Q ground truth, P estimate, translation
error ||t(E)|| / length and rotation error acos(clip((tr E - 1) / 2)) / length; the metric is the mean over all
segments. The devkit stores distances, errors and sums as C `float`; doing the same here keeps the segment ends and
the small rotation errors (where float32 rounding of the trace dominates) identical to the devkit's output: on
KITTI 00 every per-segment error equals, bit for bit, that of the devkit's code compiled with g++.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.errors import VslamError

LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_FRAMES = 10
_F = np.float32


@dataclass
class KittiSegments:
    """Per-segment devkit errors: first frame, last frame, length (m), t_err and r_err per metre (float32)."""

    first_frame: np.ndarray
    last_frame: np.ndarray
    length: np.ndarray
    t_err: np.ndarray  # translation error / length (m/m)
    r_err: np.ndarray  # rotation error / length (rad/m)

    def __len__(self) -> int:
        return len(self.first_frame)


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (N,) as float32, summed exactly as the devkit's trajectoryDistances."""
    d = (poses[:-1, :3, 3] - poses[1:, :3, 3]).astype(_F)
    step = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    # np.cumsum on float32 adds sequentially in float32, like dist[i-1] + step in the C++ loop.
    return np.concatenate([np.zeros(1, _F), np.cumsum(step, dtype=_F)])


def _sequential_sum_f32(x: np.ndarray) -> np.float32:
    """Sum of float32 values added one after the other in float32 (the devkit's accumulation loop)."""
    return np.cumsum(x, dtype=_F)[-1] if len(x) else _F(0.0)


def kitti_segments(gt_poses: np.ndarray, est_poses: np.ndarray) -> KittiSegments:
    """All devkit segments and their errors for index-associated poses (N, 4, 4) T_w_c."""
    if len(gt_poses) != len(est_poses):
        raise VslamError(
            f"the KITTI metric needs one estimated pose per ground-truth pose: {len(gt_poses)} ground-truth poses but "
            f"{len(est_poses)} estimated; write a pose for every frame"
        )
    if len(gt_poses) < 2:
        raise VslamError("the KITTI metric needs at least two poses")
    dist = trajectory_distances(gt_poses)
    first = np.arange(0, len(gt_poses), STEP_FRAMES)
    lengths = np.asarray(LENGTHS_M, dtype=_F)
    # lastFrameFromSegmentLength: first i with dist[i] > dist[first] + len, compared in float32.
    threshold = (dist[first][:, None] + lengths[None, :]).astype(_F)
    last = np.searchsorted(dist, threshold.ravel(), side="right").reshape(threshold.shape)
    valid = last < len(gt_poses)  # the devkit's `continue` on -1; row-major order = its loop order
    f_idx = np.broadcast_to(first[:, None], last.shape)[valid]
    l_idx = last[valid]
    seg_len = np.broadcast_to(lengths[None, :], last.shape)[valid]

    # The devkit inverts with a general matrix inverse, not the rigid (R^T, -R^T t): pose files hold rotations
    # rounded to ~7 digits, and for such slightly non-orthonormal R the two differ enough to move the trace.
    inv = np.linalg.inv
    delta_gt = inv(gt_poses[f_idx]) @ gt_poses[l_idx]
    delta_est = inv(est_poses[f_idx]) @ est_poses[l_idx]
    E = inv(delta_est) @ delta_gt
    # rotationError: a, b, c are floats; d = 0.5*(a+b+c-1.0) in double from the float sum, stored as float.
    abc = (E[:, 0, 0].astype(_F) + E[:, 1, 1].astype(_F)) + E[:, 2, 2].astype(_F)
    d = (0.5 * (abc.astype(np.float64) - 1.0)).astype(_F)
    # acos of a float is C's acosf, correctly rounded; numpy's float32 arccos is not (off by an ulp for ~30 % of
    # segments here), while the double acos rounded to float32 gives acosf's result.
    r = np.arccos(np.clip(d, _F(-1.0), _F(1.0)).astype(np.float64)).astype(_F)
    # translationError: dx, dy, dz are floats.
    t3 = E[:, :3, 3].astype(_F)
    t = np.sqrt(t3[:, 0] * t3[:, 0] + t3[:, 1] * t3[:, 1] + t3[:, 2] * t3[:, 2])
    return KittiSegments(f_idx.copy(), l_idx.copy(), seg_len.copy(), (t / seg_len).astype(_F), (r / seg_len).astype(_F))


def kitti_metric(gt_poses: np.ndarray, est_poses: np.ndarray) -> tuple[dict, KittiSegments]:
    """Devkit summary {t_err_percent, r_err_deg_per_100m, n_segments, per_length} and the segments it came from."""
    seg = kitti_segments(gt_poses, est_poses)
    if len(seg) == 0:
        dist = trajectory_distances(gt_poses)
        raise VslamError(
            f"the ground truth covers only {float(dist[-1]):.1f} m; the KITTI metric needs more than "
            f"{LENGTHS_M[0]:.0f} m of path (its shortest segment)"
        )
    num = _F(len(seg))
    t_mean = float(_sequential_sum_f32(seg.t_err) / num)
    r_mean = float(_sequential_sum_f32(seg.r_err) / num)
    per_length = {}
    for length in LENGTHS_M:
        sel = np.abs(seg.length - _F(length)) < 1.0
        n = int(np.count_nonzero(sel))
        if n < 3:  # the devkit's error plots need at least 3 segments of a length
            continue
        per_length[f"{length:.0f}"] = {
            "t_err_percent": 100.0 * float(_sequential_sum_f32(seg.t_err[sel]) / _F(n)),
            "r_err_deg_per_100m": float(_sequential_sum_f32(seg.r_err[sel]) / _F(n)) * 180.0 / np.pi * 100.0,
            "n_segments": n,
        }
    summary = {
        "t_err_percent": 100.0 * t_mean,
        "r_err_deg_per_100m": r_mean * 180.0 / np.pi * 100.0,
        "t_err": t_mean,
        "r_err_rad_per_m": r_mean,
        "n_segments": int(len(seg)),
        "per_length": per_length,
    }
    return summary, seg
