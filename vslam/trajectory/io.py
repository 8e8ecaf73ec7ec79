"""Readers and writers of trajectory files: KITTI (12 numbers a line), TUM (t x y z qx qy qz qw), EuRoC csv."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.se3 import make_pose
from vslam.geometry.so3 import quat_to_rotmat, rotmat_to_quat
from vslam.trajectory.core import Trajectory

FORMATS = ("kitti", "tum", "euroc")


def _text_lines(path: Path) -> list[str]:
    """The lines of a trajectory file; VslamError naming it when it is missing, unreadable or not text."""
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: trajectory file not found; check the path")
    try:
        return path.read_text().splitlines()
    except UnicodeDecodeError:
        raise VslamError(f"{path}: not a text file; a trajectory file holds lines of numbers") from None
    except OSError as exc:
        raise VslamError(f"{path}: cannot read it ({exc.strerror}); check its permissions") from None


def _load_numbers(path: Path, delimiter: str | None = None) -> np.ndarray:
    """Numeric rows of a text file, skipping blank lines and lines starting with '#' (or a letter: headers);
    VslamError for a line that is not numbers, a NaN or infinite value, or rows of different lengths."""
    path = Path(path)
    rows = []
    for lineno, line in enumerate(_text_lines(path), 1):
        s = line.strip()
        if not s or s.startswith("#") or s[0].isalpha():
            continue
        try:
            rows.append([float(x) for x in (s.split(delimiter) if delimiter else s.replace(",", " ").split())])
        except ValueError:
            raise VslamError(f"{path}:{lineno}: not a line of numbers: {s[:60]!r}") from None
        if not np.all(np.isfinite(rows[-1])):
            raise VslamError(f"{path}:{lineno}: NaN or infinite value in {s[:60]!r}; the file is damaged")
    if not rows:
        raise VslamError(f"{path}: no poses found; the file is empty")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise VslamError(f"{path}: lines have different numbers of values {sorted(widths)}; the file is damaged")
    return np.array(rows, dtype=np.float64)


def detect_format(path: str | Path) -> str:
    """Guess 'kitti', 'tum' or 'euroc' from a trajectory file's first data line."""
    path = Path(path)
    for line in _text_lines(path):
        s = line.strip()
        if not s or s.startswith("#") or s[0].isalpha():
            continue
        n_comma = s.count(",")
        n = len(s.replace(",", " ").split())
        if n == 12:
            return "kitti"
        if n == 8 and n_comma == 0:
            return "tum"
        if n_comma > 0 and n >= 8:
            return "euroc"
        if n == 8:
            return "tum"
        break
    raise VslamError(
        f"{path}: cannot tell the trajectory format (expected 12 numbers a line for KITTI, 8 for TUM, "
        "or a EuRoC csv); pass the format explicitly"
    )


def read_kitti(path: str | Path, timestamps: np.ndarray | str | Path | None = None) -> Trajectory:
    """Read a KITTI pose file (3x4 row-major T_w_c per line); timestamps from an array or a times file, else 0..N-1."""
    data = _load_numbers(Path(path))
    if data.shape[1] != 12:
        raise VslamError(f"{path}: a KITTI pose file has 12 numbers a line, found {data.shape[1]}")
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :] = data.reshape(-1, 3, 4)
    if timestamps is None:
        t = np.arange(len(poses), dtype=np.float64)
    elif isinstance(timestamps, (str, Path)):
        t = _load_numbers(Path(timestamps))[:, 0]
    else:
        t = np.asarray(timestamps, dtype=np.float64)
    if len(t) != len(poses):
        raise VslamError(f"{path}: {len(poses)} poses but {len(t)} timestamps; give one timestamp per pose")
    return Trajectory(t, poses)


def write_kitti(path: str | Path, traj: Trajectory) -> None:
    """Write poses as KITTI lines (3x4 row-major T_w_c, 12 numbers, full float precision)."""
    rows = traj.poses[:, :3, :].reshape(-1, 12)
    np.savetxt(path, rows, fmt="%.17g")


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM file: 't x y z qx qy qz qw' a line, seconds and metres, camera-to-world."""
    data = _load_numbers(Path(path))
    if data.shape[1] != 8:
        raise VslamError(f"{path}: a TUM file has 8 numbers a line (t x y z qx qy qz qw), found {data.shape[1]}")
    return Trajectory(data[:, 0], make_pose(quat_to_rotmat(_unit_quaternions(data[:, 4:8], path)), data[:, 1:4]))


def _unit_quaternions(q: np.ndarray, path: Path) -> np.ndarray:
    """Quaternions (N, 4) as given (quat_to_rotmat normalises them); VslamError naming the first pose whose
    quaternion has (nearly) zero length."""
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(~(norm > 1e-6))
    if len(bad):
        raise VslamError(f"{path}: pose {int(bad[0]) + 1} has a quaternion of length {norm[bad[0]]:.3g}; a rotation "
                         "needs a unit quaternion: the file is damaged")
    return q


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write a TUM file: 't x y z qx qy qz qw' a line with full float precision."""
    q = rotmat_to_quat(traj.rotations)
    np.savetxt(path, np.column_stack([traj.timestamps, traj.positions, q]), fmt="%.17g")


def read_euroc(path: str | Path) -> Trajectory:
    """Read a EuRoC csv: 'timestamp_ns, px, py, pz, qw, qx, qy, qz[, ...]' (ground truth or our own output)."""
    data = _load_numbers(Path(path))
    if data.shape[1] < 8:
        raise VslamError(f"{path}: a EuRoC csv needs at least 8 columns (t_ns, p xyz, q wxyz), found {data.shape[1]}")
    q_xyzw = _unit_quaternions(data[:, [5, 6, 7, 4]], path)
    return Trajectory(data[:, 0] * 1e-9, make_pose(quat_to_rotmat(q_xyzw), data[:, 1:4]))


def write_euroc(path: str | Path, traj: Trajectory) -> None:
    """Write a EuRoC csv with nanosecond integer timestamps and [w, x, y, z] quaternions."""
    q = rotmat_to_quat(traj.rotations)
    t_ns = np.round(traj.timestamps * 1e9).astype(np.int64)
    with open(path, "w") as f:
        f.write("#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], "
                "q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []\n")
        for t, p, qq in zip(t_ns, traj.positions, q):
            vals = [float(v) for v in (p[0], p[1], p[2], qq[3], qq[0], qq[1], qq[2])]
            f.write(f"{t}," + ",".join(repr(v) for v in vals) + "\n")


def read_trajectory(path: str | Path, fmt: str | None = None, timestamps=None) -> Trajectory:
    """Read a trajectory file in 'kitti', 'tum' or 'euroc' format (detected when fmt is None)."""
    fmt = fmt or detect_format(path)
    if fmt == "kitti":
        return read_kitti(path, timestamps)
    if fmt == "tum":
        return read_tum(path)
    if fmt == "euroc":
        return read_euroc(path)
    raise VslamError(f"unknown trajectory format {fmt!r}; use one of {', '.join(FORMATS)}")


def write_trajectory(path: str | Path, traj: Trajectory, fmt: str) -> None:
    """Write a trajectory file in 'kitti', 'tum' or 'euroc' format."""
    writers = {"kitti": write_kitti, "tum": write_tum, "euroc": write_euroc}
    if fmt not in writers:
        raise VslamError(f"unknown trajectory format {fmt!r}; use one of {', '.join(FORMATS)}")
    writers[fmt](path, traj)
