"""Per-keyframe dense depth: OpenCV's StereoSGBM on the rectified pair, left-right consistency, depth in metres."""

from __future__ import annotations

import cv2
import numpy as np

from vslam.dense.params import DenseParams
from vslam.geometry.camera import StereoCamera


class DenseStereo:
    """StereoSGBM (left and right matchers) with a left-right consistency filter; `depth` per rectified pair."""

    def __init__(self, params: DenseParams):
        self.params = p = params
        bs = int(p.block_size) | 1
        n_disp = int(np.ceil(p.num_disparities / 16.0) * 16)
        self.left = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=n_disp, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=-1,
            uniquenessRatio=int(p.uniqueness_ratio), speckleWindowSize=100, speckleRange=2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        self.right = cv2.ximgproc.createRightMatcher(self.left)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Left disparity (H, W) float32 px that passed the left-right check (NaN where it failed or is missing)."""
        d_l = self.left.compute(left, right).astype(np.float32) / 16.0
        d_r = -self.right.compute(right, left).astype(np.float32) / 16.0  # the right matcher's disparities are < 0
        return left_right_consistent(d_l, d_r, self.params.lr_max_diff_px)

    def depth(self, left: np.ndarray, right: np.ndarray, camera: StereoCamera, offset_px: float = 0.0) -> np.ndarray:
        """Depth (H, W) float32 metres of the left image (0 where unknown, beyond depth_max_m, too far for
        max_depth_error_m, or nearer than the search range); `offset_px` is the run's disparity offset (true d =
        measured d + offset)."""
        p = self.params
        d = self.disparity(left, right) + np.float32(offset_px)
        # z = fb / d, dz = fb / d^2 * sigma_d: the depth error stays below max_depth_error_m where d >= this.
        d_precise = np.sqrt(camera.fx * camera.baseline * p.disparity_sigma_px / max(p.max_depth_error_m, 1e-9))
        ok = np.isfinite(d) & (d >= max(p.min_disparity_px, d_precise))
        z = np.zeros(d.shape, np.float32)
        z[ok] = np.float32(camera.fx * camera.baseline) / d[ok]
        z[z > self.params.depth_max_m] = 0.0
        return z


def left_right_consistent(d_left: np.ndarray, d_right: np.ndarray, max_diff_px: float) -> np.ndarray:
    """d_left (H, W) px where the right image's disparity at the matched column u - d agrees within max_diff_px;
    NaN elsewhere (and where either is invalid, <= 0). d_right: positive disparities of the right image."""
    h, w = d_left.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    ur = np.rint(u - d_left).astype(np.int64)
    inside = (d_left > 0) & (ur >= 0) & (ur < w)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    dr = np.where(inside, d_right[rows, np.clip(ur, 0, w - 1)], np.nan)
    ok = inside & (dr > 0) & (np.abs(d_left - dr) <= max_diff_px)
    return np.where(ok, d_left, np.nan).astype(np.float32)
