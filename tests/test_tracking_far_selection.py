"""Which observations keep their disparity in tracking (stereo.far_by_point_depth), against exact truth: a rig
moved 1 m forward among points at 10-60 m, exact map points, Gaussian disparity noise on the current frame only."""

from __future__ import annotations

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.params import MotionParams, StereoParams
from vslam.tracking.motion import refine_pose
from vslam.tracking.stereo_matching import depth_from_disparity, point_is_far

CAM = StereoCamera(718.856, 718.856, 607.1928, 185.2157, 0.54, 1241, 376)


def _scene(rng: np.random.Generator, n: int = 1500) -> np.ndarray:
    """World points (n, 3) m in front of the first camera (identity pose): 10-60 m, across the whole image."""
    z = rng.uniform(10.0, 60.0, n)
    u = rng.uniform(20, CAM.width - 20, n)
    v = rng.uniform(20, CAM.height - 20, n)
    return CAM.backproject(np.column_stack([u, v]), z)


def _steps(rule: str, trials: int = 12, sigma_d: float = 0.5, z_range: tuple[float, float] = (10.0, 60.0)
           ) -> np.ndarray:
    """Estimated / true step length per trial with the far flag taken from the measured disparity ('measured') or
    from the map point's depth ('point'), solved on the points at true depths in z_range (m)."""
    rng = np.random.default_rng(4)
    sp, mp = StereoParams(), MotionParams()
    out = []
    for _ in range(trials):
        pts = _scene(rng)
        T = np.eye(4)
        T[2, 3] = 1.0  # 1 m forward
        pc = pts - T[:3, 3]
        uvr = CAM.project_stereo(pc)
        keep = (uvr[:, 0] > 0) & (uvr[:, 0] < CAM.width) & (pc[:, 2] >= z_range[0]) & (pc[:, 2] < z_range[1])
        pts, pc, uvr = pts[keep], pc[keep], uvr[keep]
        uv = uvr[:, :2] + rng.normal(0.0, 0.5, (len(pc), 2))
        d = uvr[:, 0] - uvr[:, 2] + rng.normal(0.0, sigma_d, len(pc))
        dep = depth_from_disparity(uv[:, 0] - d, d, CAM, sp)
        far = point_is_far(pts, T, CAM, sp) if rule == "point" else dep.far
        meas = np.column_stack([uv, dep.u_right])
        est = refine_pose(T.copy(), pts, meas, dep.valid & ~far, np.full(len(pc), 1.0), sp.disparity_sigma_px,
                          CAM, mp)
        out.append(np.linalg.norm(est.pose[:3, 3]) / 1.0)
    return np.array(out)


def test_measured_far_flag_keeps_over_read_disparities():
    """Near the threshold (21.6 m) the measured flag keeps a disparity only when its noise read it large: the
    kept ones average > +0.1 px, the point-depth rule keeps them unbiased (|mean| < 0.03 px)."""
    rng = np.random.default_rng(5)
    sp = StereoParams()
    z = rng.uniform(19.0, 25.0, 20000)
    d_true = CAM.bf / z
    d = d_true + rng.normal(0.0, 0.5, len(z))
    dep = depth_from_disparity(np.full(len(z), 600.0) - d, d, CAM, sp)
    pts = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    by_point = ~point_is_far(pts, np.eye(4), CAM, sp)
    assert (d - d_true)[dep.valid & ~dep.far].mean() > 0.1
    assert abs((d - d_true)[by_point].mean()) < 0.03


def test_the_threshold_selection_does_not_reach_the_step():
    """The step solved with exact map points and noisy current disparities (0.5 px) reads within 0.15 % of the
    truth under either rule, over the whole 10-60 m scene and on the points at 18-30 m that straddle the threshold
    alone: the over-read disparities the measured rule keeps are too few, and too weak beside the pixels, to move
    it (session 12's answer to the selection hypothesis; raw 0001's depth bands move by < 0.1 point with it)."""
    for z_range in ((10.0, 60.0), (18.0, 30.0)):
        for rule in ("measured", "point"):
            steps = _steps(rule, z_range=z_range)
            assert abs(steps.mean() - 1.0) < 0.0015, (z_range, rule, steps)
