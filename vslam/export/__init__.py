"""Output layer: write maps and models in formats other tools read (PLY point clouds, COLMAP models).

It knows only arrays in the world frame (metres) and the camera model, not how the map was made.
The g2o pose-graph writer lives with the graph itself, in `vslam.backend`.
"""

from vslam.export.ply import read_ply, write_ply
from vslam.export.colmap import reprojection_errors, write_colmap_model

__all__ = ["write_ply", "read_ply", "write_colmap_model", "reprojection_errors"]
