"""Stereo correspondences without right-image features: block matching on a coarse pyramid level gives each left
feature a candidate right column, which the level-0 SAD + parabola refinement of stereo_matching makes sub-pixel.

The right image is not described by ORB at all (its extraction and the row-band descriptor matching are about a
third of the front-end's CPU). The disparity itself still comes from the level-0 zero-mean SAD and parabola of
`subpixel_right_column`, as with descriptor matching; only the candidate is found another way."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.params import StereoParams
from vslam.tracking.features import Features
from vslam.tracking.stereo_matching import StereoDepth, depth_from_disparity, refined_depth, subpixel_right_column

# cv2.StereoBM's disparities are fixed point with 4 fractional bits; an unmatched pixel reads (min - 1) * 16.
_BM_SCALE = 16.0


@dataclass
class CoarseDisparity:
    """Block-matching disparities of a rectified pair on pyramid level `level` (cv2.pyrDown applied `level`
    times): `disparity` (h_c, w_c) float32 in level-0 pixels, nan where block matching found none."""

    disparity: np.ndarray
    level: int

    @property
    def factor(self) -> int:
        """Level-0 pixels per coarse pixel (2^level)."""
        return 1 << self.level


def coarse_levels(image: np.ndarray, level: int) -> np.ndarray:
    """`image` (uint8 grey) reduced by cv2.pyrDown `level` times: coarse pixel (x, y) is centred on level-0 pixel
    (2^level x, 2^level y)."""
    out = image
    for _ in range(level):
        out = cv2.pyrDown(out)
    return out


def bm_disparities(max_disparity_px: float, level: int) -> int:
    """cv2.StereoBM's numDisparities (a multiple of 16, coarse pixels) covering `max_disparity_px` level-0 px."""
    return max(16, 16 * math.ceil(max_disparity_px / (1 << level) / 16.0))


def coarse_disparity(left_img: np.ndarray, right_img: np.ndarray, params: StereoParams) -> CoarseDisparity:
    """Block-matching disparity map (level-0 px) of a rectified uint8 pair on level params.block_level, with
    cv2.StereoBM (block params.block_size, uniqueness params.block_uniqueness) over params.block_max_disparity_px."""
    level = params.block_level
    left_c, right_c = coarse_levels(left_img, level), coarse_levels(right_img, level)
    n_disp = bm_disparities(params.block_max_disparity_px, level)
    # StereoBM leaves the first numDisparities columns unmatched; a replicated margin of that width on the left of
    # both images lets every real column be searched (candidates that fall into the margin leave the right image,
    # and the level-0 refinement drops them).
    left_p = cv2.copyMakeBorder(left_c, 0, 0, n_disp, 0, cv2.BORDER_REPLICATE)
    right_p = cv2.copyMakeBorder(right_c, 0, 0, n_disp, 0, cv2.BORDER_REPLICATE)
    bm = cv2.StereoBM_create(numDisparities=n_disp, blockSize=params.block_size)
    bm.setUniquenessRatio(params.block_uniqueness)
    bm.setTextureThreshold(params.block_texture)
    raw = bm.compute(left_p, right_p)[:, n_disp:]
    disp = raw.astype(np.float32) / np.float32(_BM_SCALE)
    disp[raw < 0] = np.nan
    return CoarseDisparity(disp * np.float32(1 << level), level)


def candidate_right_columns(coarse: CoarseDisparity, uv: np.ndarray) -> np.ndarray:
    """Right-image columns (N,) px of left features at level-0 positions `uv` (N, 2) from the coarse disparity at
    their nearest coarse pixel (nan: none)."""
    h, w = coarse.disparity.shape
    f = coarse.factor
    x = np.clip(np.rint(uv[:, 0] / f).astype(np.int64), 0, w - 1)
    y = np.clip(np.rint(uv[:, 1] / f).astype(np.int64), 0, h - 1)
    return uv[:, 0] - coarse.disparity[y, x].astype(np.float64)


def match_stereo_block(
    left: Features, coarse: CoarseDisparity, left_img: np.ndarray, right_img: np.ndarray,
    camera: StereoCamera, params: StereoParams,
) -> StereoDepth:
    """Depth of each left feature from the coarse block-matching candidate refined at level 0 (SAD over
    +-params.block_refine_search px, parabola), as match_stereo's descriptor candidates are; a match must also be
    distinct along the row (params.block_distinct_ratio), the check the descriptors' ratio test made."""
    if len(left) == 0:
        return depth_from_disparity(np.zeros(0), np.zeros(0), camera, params)
    max_d = params.max_disparity_px or camera.bf / params.min_depth
    cand = candidate_right_columns(coarse, left.uv)
    q = np.flatnonzero(np.isfinite(cand))
    ur, ul0, good = subpixel_right_column(
        left_img, right_img, left.uv[q, 0], left.uv[q, 1], cand[q],
        params.subpixel_half_window, params.block_refine_search, distinct_ratio=params.block_distinct_ratio,
        edge_px=params.edge_check_px,
    )
    return refined_depth(left.uv[:, 0], q, ul0, ur, good, max_d, camera, params)
