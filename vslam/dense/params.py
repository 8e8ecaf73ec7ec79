"""Settings of the dense mesh (config section `dense`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DenseParams:
    """StereoSGBM, left-right consistency and TSDF fusion settings (pixels, metres)."""

    num_disparities: int = 128  # SGBM search range in px (rounded up to a multiple of 16): depth >= fx*b / this
    block_size: int = 5  # SGBM matching block (odd, px)
    uniqueness_ratio: int = 10  # SGBM: best cost must beat the second best by this percentage
    lr_max_diff_px: float = 1.0  # left-right consistency: |d_left - d_right| at the matched pixel, px
    min_disparity_px: float = 2.0  # nearer than fx*b/2 px only: far depths are too noisy to fuse
    depth_max_m: float = 25.0  # depths beyond are not fused
    # ... nor depths whose expected error z^2 / (fx b) * disparity_sigma_px exceeds this (far stereo is coarse)
    max_depth_error_m: float = 0.15
    disparity_sigma_px: float = 0.25
    voxel_m: float = 0.05  # TSDF voxel edge
    trunc_voxels: float = 4.0  # TSDF truncation distance in voxels
    keyframe_stride: int = 1  # fuse every k-th keyframe
    min_views: int = 1  # the mesh keeps voxels observed by at least this many keyframes
    max_dense_points: int = 2_000_000  # dense_points.ply is voxel-downsampled beyond this
