"""Dense reconstruction from a finished run: per keyframe a StereoSGBM disparity filtered by left-right consistency,
fused with the final (loop-corrected) keyframe poses into Open3D's ScalableTSDFVolume; mesh.ply (vertex colours),
dense_points.ply and a rendered picture (mesh_view.png) for the run report.

It knows geometry, the datasets' frames, OpenCV and Open3D; it reads the run folder (keyframe poses, sequence path,
camera, disparity offset) through `vslam.viz.run_files`, not the SLAM pipeline's objects."""

from vslam.dense.params import DenseParams

__all__ = ["DenseParams"]
