"""PLY point clouds as Open3D writes them (binary little-endian, double x y z, uchar red green blue), so that Open3D,
MeshLab and CloudCompare read them unchanged. Our own layout is written and read with numpy: importing Open3D costs
about a second of every run's finish; any other PLY is read through Open3D."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.errors import VslamError

_XYZ = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
_RGB = [("red", "u1"), ("green", "u1"), ("blue", "u1")]
_PLY_TYPES = {"<f8": "double", "u1": "uchar"}


def _colors_to_uint8(colors: np.ndarray, n: int, path: Path) -> np.ndarray:
    """Colours (N, 3) as uint8 0-255; uint8 input is kept, floats must lie in [0, 1] and are rounded as Open3D does."""
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise VslamError(f"{path}: colors must have shape ({n}, 3) like the points, got {c.shape}")
    if c.dtype == np.uint8:
        return c
    c = c.astype(np.float64)
    if c.size and (c.min() < 0.0 or c.max() > 1.0):
        raise VslamError(f"{path}: float colors must lie in [0, 1] (pass uint8 for 0-255 values)")
    return np.round(c * 255.0).astype(np.uint8)


def _header(n: int, fields: list[tuple[str, str]]) -> bytes:
    """The PLY header of n vertices with `fields` (name, numpy dtype), as Open3D writes it."""
    lines = ["ply", "format binary_little_endian 1.0", "comment Created by vslam", f"element vertex {n}"]
    lines += [f"property {_PLY_TYPES[t]} {name}" for name, t in fields]
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


def write_ply(path: str | Path, points_w: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write world points (N, 3) in metres, optional RGB colours (N, 3) uint8 or floats in [0, 1], as a binary PLY."""
    path = Path(path)
    pts = np.asarray(points_w, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise VslamError(f"{path}: points must have shape (N, 3), got {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        raise VslamError(f"{path}: {int((~finite).sum())} points are NaN/inf; drop them before writing")
    fields = _XYZ + (_RGB if colors is not None else [])
    rows = np.empty(len(pts), dtype=fields)
    for i, (name, _) in enumerate(_XYZ):
        rows[name] = pts[:, i]
    if colors is not None:
        rgb = _colors_to_uint8(colors, len(pts), path)
        for i, (name, _) in enumerate(_RGB):
            rows[name] = rgb[:, i]
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(path, "wb") as f:  # binary, uncompressed: exact float64 round trip, readable by every PLY reader
            f.write(_header(len(pts), fields))
            f.write(rows.tobytes())
    except OSError as exc:
        raise VslamError(f"{path}: could not write the PLY file ({exc.strerror}); is the folder writable?") from exc
    return path


def _read_own_layout(path: Path) -> tuple[np.ndarray, np.ndarray | None] | None:
    """Points and float colours of a PLY in the layout write_ply writes; None for any other layout."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply" or f.readline().strip() != b"format binary_little_endian 1.0":
            return None
        n, props = None, []
        for _ in range(64):
            words = f.readline().split()
            if not words or words[0] == b"comment":
                continue
            if words[0] == b"end_header":
                break
            if words[0] == b"element" and len(words) == 3 and words[1] == b"vertex" and n is None:
                n = int(words[2])
            elif words[0] == b"property" and len(words) == 3 and n is not None:
                props.append((words[2].decode("ascii"), words[1].decode("ascii")))
            else:
                return None
        else:
            return None
        fields = _XYZ + _RGB
        as_written = [(name, _PLY_TYPES[t]) for name, t in fields]
        if n is None or props not in (as_written[:3], as_written):
            return None
        rows = np.fromfile(f, dtype=fields[: len(props)], count=n)
    if len(rows) != n:
        raise VslamError(f"{path}: truncated PLY file ({len(rows)} of {n} vertices); write it again")
    pts = np.stack([rows[name] for name, _ in _XYZ], axis=1).astype(np.float64)
    cols = np.stack([rows[name] for name, _ in _RGB], axis=1) / 255.0 if len(props) == 6 else None
    return pts, cols


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (N, 3) in metres and colours (N, 3) float in [0, 1] (or None) of a PLY file: write_ply's layout with
    numpy, any other through Open3D."""
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: no such PLY file")
    own = _read_own_layout(path)
    if own is not None:
        return own
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path), format="ply")
    pts = np.asarray(cloud.points, dtype=np.float64)
    cols = np.asarray(cloud.colors, dtype=np.float64) if cloud.has_colors() else None
    return pts, cols
