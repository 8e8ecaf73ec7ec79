"""PLY point clouds through Open3D, so that Open3D (and MeshLab, CloudCompare) read them unchanged."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.errors import VslamError


def _colors_to_unit(colors: np.ndarray, n: int, path: Path) -> np.ndarray:
    """Colours (N, 3) as float64 in [0, 1]; uint8 input is scaled by 1/255, floats must already be in [0, 1]."""
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise VslamError(f"{path}: colors must have shape ({n}, 3) like the points, got {c.shape}")
    if c.dtype == np.uint8:
        return c.astype(np.float64) / 255.0
    c = c.astype(np.float64)
    if c.size and (c.min() < 0.0 or c.max() > 1.0):
        raise VslamError(f"{path}: float colors must lie in [0, 1] (pass uint8 for 0-255 values)")
    return c


def write_ply(path: str | Path, points_w: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write world points (N, 3) in metres, optional RGB colours (N, 3) uint8 or floats in [0, 1], as a binary PLY."""
    import open3d as o3d

    path = Path(path)
    pts = np.asarray(points_w, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise VslamError(f"{path}: points must have shape (N, 3), got {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        raise VslamError(f"{path}: {int((~finite).sum())} points are NaN/inf; drop them before writing")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(_colors_to_unit(colors, len(pts), path))
    path.parent.mkdir(parents=True, exist_ok=True)
    # Binary, uncompressed: exact float64 round trip and readable by every PLY reader.
    if not o3d.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=False):
        raise VslamError(f"{path}: Open3D could not write the file (is the folder writable?)")
    return path


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (N, 3) in metres and colours (N, 3) float in [0, 1] (or None) of a PLY file, read with Open3D."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: no such PLY file")
    cloud = o3d.io.read_point_cloud(str(path), format="ply")
    pts = np.asarray(cloud.points, dtype=np.float64)
    cols = np.asarray(cloud.colors, dtype=np.float64) if cloud.has_colors() else None
    return pts, cols
