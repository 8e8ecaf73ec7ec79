"""The posterior depth of a stereo point given the disparities the rig sees (Tweedie's formula, empirical Bayes).

A map point's depth is used as a regressor: tracking solves each step on the map points' positions with their
errors ignored, and that step comes out as sum(rho rho^) / sum(rho^2) of the truth (errors in variables; rho the
inverse depth, rho^ the map's). That is 1 only when rho^ is the posterior mean E[rho | measurement], not the
measurement itself nor a depth debiased for Jensen's inequality (fx b / d is biased far, so map.point_depth_debias
moves points near, which makes the regression worse). For a disparity d^ with Gaussian noise sigma the posterior
mean is d^ + sigma^2 (log p)'(d^) (Tweedie), p the density of the measured disparities, which each keyframe
measures by itself: with u = log d and g = d (log p_u)'(u), E[d | d^] = d^ + (g - 1) sigma^2 / d^, i.e. the form of
the depth debias d + k sigma^2 / d with a k = g - 1 read from the data, point by point. Where the features'
log-disparity density is flat (p_d ~ 1 / d) k = -1: the point is placed farther, not nearer; where the density
falls off towards small disparities (few points beyond the last facades, and a point is stereo only while its
measured disparity exceeds the matcher's minimum) k > -1 and down to the truncation it turns positive: the
selection correction. The same k moves a windowed BA's points along their rays by -k var_r / r.
"""

from __future__ import annotations

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.tracking.stereo_matching import StereoDepth


def log_density_slope(d_query: np.ndarray, d_sample: np.ndarray, bandwidth: float = 0.25,
                      leave_one_out: bool = False) -> np.ndarray:
    """(d/du) log p_u at u = log d_query (N,) for the density p_u of u = log d over the positive disparities
    d_sample (M,) px, a Gaussian kernel estimate of width `bandwidth` in log d; leave_one_out: d_query is d_sample
    and each point's own kernel is left out. 0 where the sample has no weight near the query."""
    q = np.log(np.maximum(np.asarray(d_query, float), 1e-9))
    s = np.log(np.asarray(d_sample, float)[np.asarray(d_sample) > 0])
    out = np.zeros(len(q))
    if len(s) < 2 or len(q) == 0:
        return out
    h2 = bandwidth * bandwidth
    for lo in range(0, len(q), 512):  # (512, M) blocks: bounded memory for any sample
        diff = s[None, :] - q[lo:lo + 512, None]
        w = np.exp(-0.5 * diff * diff / h2)
        if leave_one_out:
            idx = np.arange(lo, min(lo + 512, len(q)))
            w[idx - lo, idx] = 0.0
        den = w.sum(axis=1)
        num = (w * diff).sum(axis=1) / h2
        out[lo:lo + 512] = np.where(den > 1e-12, num / np.maximum(den, 1e-300), 0.0)
    return out


def posterior_debias_factor(d_query: np.ndarray, d_sample: np.ndarray, bandwidth: float = 0.25,
                            leave_one_out: bool = False, k_limits: tuple[float, float] = (-4.0, 4.0)) -> np.ndarray:
    """k (N,) such that d + k sigma^2 / d is the posterior mean of the disparity d_query (N,) px among the measured
    disparities d_sample (M,) px (Tweedie in log d: k = g - 1, g the log density's slope in log d), clipped to
    k_limits (the kernel estimate is noisy where the sample is thin)."""
    g = log_density_slope(d_query, d_sample, bandwidth, leave_one_out)
    return np.clip(g - 1.0, *k_limits)


def bundle_posterior_factor(points: np.ndarray, T_w_c: np.ndarray, stereos: list[StereoDepth],
                            camera: StereoCamera, bandwidth: float = 0.25) -> np.ndarray:
    """k (N,) of a windowed BA's world points (N, 3) m for debias_points_along_rays: the Tweedie factor of each
    point's disparity fx b / z at the keyframe T_w_c (its newest) among the window keyframes' measured disparities
    (`stereos`)."""
    z = (points - T_w_c[:3, 3]) @ T_w_c[:3, 2]
    d = camera.bf / np.maximum(z, 1e-6)
    k = posterior_debias_factor(d, np.concatenate([s.disparity[s.valid] for s in stereos]), bandwidth)
    return np.where(z > 0, k, 0.0)
