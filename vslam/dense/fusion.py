"""TSDF fusion of keyframe depth maps in a spatially hashed voxel-block volume (Open3D's VoxelBlockGrid, the tensor
successor of ScalableTSDFVolume): a triangle mesh with vertex colours and the fused point cloud, both in the world
frame of the given poses T_w_c.

Why not `o3d.pipelines.integration.ScalableTSDFVolume` itself: in the open3d-cpu 0.20 wheel used here it extracts
an empty mesh (and an empty voxel cloud) even for a fronto-parallel plane integrated four times, where
UniformTSDFVolume and VoxelBlockGrid, fed the same images, give the plane."""

from __future__ import annotations

import numpy as np

from vslam.dense.params import DenseParams
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse

DEPTH_SCALE = 1000.0  # depths go in as uint16 millimetres (the (uint16 depth, uint8 colour) input Open3D takes)


class TsdfFusion:
    """A voxel-block TSDF volume (voxel and truncation from DenseParams) fed with (grey image, depth, T_w_c)."""

    def __init__(self, camera: StereoCamera, params: DenseParams):
        import open3d as o3d
        import open3d.core as o3c

        self._o3d, self._o3c = o3d, o3c
        self.params = params
        self.device = o3c.Device("CPU:0")
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=(1, 1, 3), voxel_size=params.voxel_m, block_resolution=8, block_count=40000,
            device=self.device)
        self.K = o3c.Tensor(camera.K.astype(np.float64), o3c.float64)
        self.n_views = 0

    def integrate(self, grey: np.ndarray, depth_m: np.ndarray, T_w_c: np.ndarray) -> None:
        """Fuse one view: uint8 grey image (H, W), depth (H, W) metres (0 = unknown), camera pose T_w_c (4x4)."""
        o3d, o3c = self._o3d, self._o3c
        mm = np.clip(np.rint(np.asarray(depth_m) * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(mm)))
        colour = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2))))
        extrinsic = o3c.Tensor(se3_inverse(np.asarray(T_w_c, np.float64)), o3c.float64)  # world -> camera
        p = self.params
        blocks = self.vbg.compute_unique_block_coordinates(depth, self.K, extrinsic, DEPTH_SCALE, p.depth_max_m,
                                                           trunc_voxel_multiplier=p.trunc_voxels)
        self.vbg.integrate(blocks, depth, colour, self.K, self.K, extrinsic, DEPTH_SCALE, p.depth_max_m,
                           trunc_voxel_multiplier=p.trunc_voxels)
        self.n_views += 1

    def mesh(self):
        """The fused surface as a legacy Open3D TriangleMesh (vertex colours in [0, 1], normals), world frame;
        voxels seen by fewer than min_views views are left out."""
        m = self.vbg.extract_triangle_mesh(weight_threshold=float(self.params.min_views) - 0.5).to_legacy()
        m.vertex_colors = self._unit_colours(m.vertex_colors)
        m.compute_vertex_normals()
        return m

    def points(self):
        """The fused surface as a legacy Open3D PointCloud (colours in [0, 1]), voxel-downsampled to at most
        max_dense_points points."""
        pc = self.vbg.extract_point_cloud(weight_threshold=float(self.params.min_views) - 0.5).to_legacy()
        pc.colors = self._unit_colours(pc.colors)
        if len(pc.points) > self.params.max_dense_points:
            factor = (len(pc.points) / self.params.max_dense_points) ** 0.5
            pc = pc.voxel_down_sample(self.params.voxel_m * factor)
        return pc

    def _unit_colours(self, colours):
        """Colours fused from uint8 images come out in 0..255: as a Vector3dVector in [0, 1] (PLY writers expect it)."""
        c = np.asarray(colours)
        if c.size and c.max() > 1.0 + 1e-6:
            c = c / 255.0
        return self._o3d.utility.Vector3dVector(np.clip(c, 0.0, 1.0))
