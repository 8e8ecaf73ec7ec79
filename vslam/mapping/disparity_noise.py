"""The rig's disparity noise measured online, and the depth debias that uses it.

fx b / d of a disparity with zero-mean noise of sigma px is a depth biased far by about z sigma^2 / d^2, and any
depth measured through its inverse (a disparity, or the parallax of a triangulation) by var_z / z. The correction
needs the noise of the rig, not a constant: the windowed BA's disparity residuals at its solution give it. A point
whose depth the BA fitted to N equally weighted disparities leaves residuals of variance sigma^2 (N - 1) / N, so
sigma^2 is read as the median of r^2 N / (N - 1) over those observations, divided by the median of chi2(1).
(Measured, session 9, every 3rd frame of KITTI raw 0001 and synthetic seed 1: the residual scatter does not grow
with the ORB octave, since the disparity is refined on a level-0 patch; it is about 0.25 px on the real rig and
0.1 px on the renders, against the model's 0.35 px x octave scale.)
"""

from __future__ import annotations

from collections import deque

import numpy as np

from vslam.geometry.batched_3x3 import inverse_sym_3x3
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse

CHI2_1_MEDIAN = 0.454936423119572  # median of chi2 with one degree of freedom


def disparity_residuals(kf: np.ndarray, pt: np.ndarray, meas: np.ndarray, T_w_c: np.ndarray, points: np.ndarray,
                        camera: StereoCamera) -> np.ndarray:
    """Measured minus predicted disparity (O,) px of observations (keyframe slot kf (O,), point slot pt (O,),
    measurement (O, 3) = u_left, v, u_right px) of world points (P, 3) m from keyframes T_w_c (K, 4, 4)."""
    T = se3_inverse(T_w_c)
    z = np.einsum("nj,nj->n", T[kf, 2, :3], points[pt]) + T[kf, 2, 3]
    return (meas[:, 0] - meas[:, 2]) - camera.bf / np.maximum(z, 1e-6)


def noise_variance_from_residuals(residuals: np.ndarray, point: np.ndarray) -> tuple[float, int]:
    """Robust disparity variance (px^2) from the residuals (O,) of points `point` (O,) whose depth was fitted to
    their N equally weighted disparities (points with N >= 2 only), and the count used."""
    n = np.bincount(point, minlength=int(point.max()) + 1 if len(point) else 0)[point] if len(point) else point
    use = n >= 2
    if not use.any():
        return float("nan"), 0
    r2 = residuals[use] ** 2 * n[use] / (n[use] - 1.0)
    return float(np.median(r2) / CHI2_1_MEDIAN), int(use.sum())


class DisparityNoise:
    """Running estimate of the disparity noise sigma (px) from the windowed BA's solutions; the model's sigma
    until `min_observations` residuals were seen."""

    def __init__(self, model_sigma_px: float, windows: int = 8, min_observations: int = 200):
        self.model_sigma_px = model_sigma_px
        self.min_observations = min_observations
        self._recent: deque[tuple[float, int]] = deque(maxlen=max(1, windows))

    @property
    def sigma_px(self) -> float:
        """The current estimate (px): the count-weighted median of the recent windows' variances, square-rooted."""
        if sum(c for _, c in self._recent) < self.min_observations:
            return self.model_sigma_px
        v = np.array([x for x, _ in self._recent])
        c = np.array([c for _, c in self._recent], float)
        order = np.argsort(v)
        cum = np.cumsum(c[order])
        return float(np.sqrt(v[order][np.searchsorted(cum, 0.5 * cum[-1])]))

    def observe(self, kf: np.ndarray, pt: np.ndarray, meas: np.ndarray, T_w_c: np.ndarray, points: np.ndarray,
                camera: StereoCamera) -> None:
        """Take one BA solution's stereo inlier observations whose disparities weigh as the model's sigma (see
        disparity_residuals for the arguments)."""
        if len(kf) == 0:
            return
        r = disparity_residuals(kf, pt, meas, T_w_c, points, camera)
        ok = np.isfinite(r)
        var, count = noise_variance_from_residuals(r[ok], pt[ok])
        if count > 0 and np.isfinite(var):
            self._recent.append((var, count))


def debias_points_along_rays(pos: np.ndarray, cov: np.ndarray, centre: np.ndarray, k: float | np.ndarray,
                             max_shift: float = 0.05) -> np.ndarray:
    """Points (N, 3) m moved towards the camera centre (3,) by k var_r / r (r: distance, var_r: the covariance
    (N, 3, 3) m^2 along the ray; k one for all or (N,), negative: away), the first-order bias of a distance
    measured through its inverse; at most max_shift r either way (the expansion means nothing for a relative depth
    sigma beyond ~20 %, nor for unbounded ones)."""
    ray = pos - centre
    r = np.linalg.norm(ray, axis=1)
    u = ray / np.maximum(r, 1e-9)[:, None]
    var_r = np.einsum("ni,nij,nj->n", u, cov, u)
    shift = k * np.clip(var_r, 0.0, None) / np.maximum(r, 1e-9)
    shift = np.where(np.isfinite(shift), np.clip(shift, -max_shift * r, max_shift * r), 0.0)
    return pos - u * shift[:, None]


def debiased_bundle_points(pos: np.ndarray, point_info: np.ndarray, centre: np.ndarray, k: float | np.ndarray,
                           noise_ratio2: float = 1.0) -> np.ndarray:
    """A windowed BA's points (N, 3) m moved by debias_points_along_rays, their covariance the inverse of the BA's
    point information (N, 3, 3) 1/m^2 times noise_ratio2 (the measured over the modelled disparity variance); a
    point without information (all its observations outliers) stays where it is."""
    # Its information is singular, so its covariance is not finite (expected, not a fault: no warning), and
    # debias_points_along_rays gives a non-finite shift no effect.
    with np.errstate(divide="ignore", invalid="ignore"):
        return debias_points_along_rays(pos, inverse_sym_3x3(point_info) * noise_ratio2, centre, k)
