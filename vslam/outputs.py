"""What a run writes as it goes: trajectories (KITTI and TUM, a line per frame, flushed), the per-frame log
(frames.csv: status, keyframes, time, memory), and the timing summary (timing.json)."""

from __future__ import annotations

import csv
import os
import resource
import sys
import types
from pathlib import Path

import numpy as np

from vslam.geometry.so3 import rotmat_to_quat
from vslam.trajectory.core import Trajectory
from vslam.trajectory.io import write_trajectory


class TrajectoryWriter:
    """Appends one pose a line to trajectory.kitti.txt and trajectory.tum, flushed, so an interruption loses nothing."""

    def __init__(self, out_dir: Path):
        self.kitti_path = out_dir / "trajectory.kitti.txt"
        self.tum_path = out_dir / "trajectory.tum"
        self._kitti = open(self.kitti_path, "w")
        self._tum = open(self.tum_path, "w")

    def append(self, timestamp: float, T_w_c: np.ndarray) -> None:
        """Write pose T_w_c (4x4) at `timestamp` seconds in both formats."""
        self._kitti.write(" ".join(f"{v:.17g}" for v in T_w_c[:3, :].ravel()) + "\n")
        q = rotmat_to_quat(T_w_c[:3, :3])
        row = np.concatenate([[timestamp], T_w_c[:3, 3], q])
        self._tum.write(" ".join(f"{v:.17g}" for v in row) + "\n")
        self._kitti.flush()
        self._tum.flush()

    def close(self) -> None:
        """Close both files."""
        self._kitti.close()
        self._tum.close()

    def rewrite(self, timestamps: np.ndarray, poses: np.ndarray) -> None:
        """Replace both (closed) files by poses (N, 4, 4) at timestamps (N,), atomically (temporary file + rename)."""
        traj = Trajectory(timestamps, poses)
        for path, fmt in ((self.kitti_path, "kitti"), (self.tum_path, "tum")):
            tmp = path.with_name(path.name + ".tmp")
            write_trajectory(tmp, traj, fmt)
            os.replace(tmp, path)



def array_bytes(*objects: object) -> int:
    """Bytes held by the numpy arrays reachable from the objects through attributes and list/dict/tuple items (each
    array once): what a structure's buffers cost."""
    total = 0
    stack = list(objects)
    seen: set[int] = set()
    while stack:
        o = stack.pop()
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            total += o.nbytes
        elif isinstance(o, (list, tuple)):
            stack.extend(o)
        elif isinstance(o, dict):
            stack.extend(o.values())
        elif hasattr(o, "__dict__") and not isinstance(o, (type, types.ModuleType, types.FunctionType)):
            stack.extend(vars(o).values())
    return total


def resident_mb() -> float:
    """Resident memory of this process in MB (Linux /proc; elsewhere the peak so far from getrusage)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 1e6 if sys.platform == "darwin" else peak / 1e3


class FrameLog:
    """frames.csv, a row per frame as it is processed (flushed): index, timestamp (s), status, keyframe flag,
    keyframes in the map, matches and inliers, frame and loop-closing ms, resident memory (MB)."""

    COLUMNS = ("frame", "timestamp", "status", "keyframe", "n_keyframes", "n_matches", "n_inliers", "frame_ms",
               "loop_ms", "rss_mb")

    def __init__(self, out_dir: Path):
        self.path = out_dir / "frames.csv"
        self._f = open(self.path, "w", newline="")
        self._w = csv.writer(self._f)
        self._w.writerow(self.COLUMNS)
        self._rss_every = 10  # /proc is read every 10th frame (and at keyframes); the other rows repeat it
        self._rss = resident_mb()

    def append(self, frame: int, timestamp: float, status: str, keyframe: bool, n_keyframes: int, n_matches: int,
               n_inliers: int, frame_ms: float, loop_ms: float) -> None:
        """Write one frame's row."""
        if keyframe or frame % self._rss_every == 0:
            self._rss = resident_mb()
        self._w.writerow((frame, f"{timestamp:.6f}", status, int(keyframe), n_keyframes, n_matches, n_inliers,
                          f"{frame_ms:.2f}", f"{loop_ms:.2f}", f"{self._rss:.1f}"))
        self._f.flush()

    def close(self) -> None:
        """Close the file."""
        self._f.close()


def read_frame_log(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of a frames.csv as arrays (numbers as float, status as str)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, np.ndarray] = {}
    for name in FrameLog.COLUMNS:
        values = [r[name] for r in rows]
        cols[name] = np.array(values) if name == "status" else np.array(values, dtype=np.float64)
    return cols


def timing_summary(stage_ms: dict[str, list[float]], frame_ms: list[float]) -> dict:
    """timing.json content: median and mean milliseconds per frame and per stage."""

    def stats(values: list[float]) -> dict:
        a = np.asarray(values, dtype=np.float64)
        if len(a) == 0:
            return {"median_ms": 0.0, "mean_ms": 0.0}
        return {"median_ms": float(np.median(a)), "mean_ms": float(np.mean(a))}

    return {
        "frame": stats(frame_ms),
        "stages": {s: stats(v) for s, v in stage_ms.items()},
        "frames": len(frame_ms),
    }


def keyframe_stats(values: list[float]) -> dict:
    """Median, mean and max milliseconds per keyframe of a per-keyframe stage."""
    a = np.asarray(values, dtype=np.float64)
    if len(a) == 0:
        return {"keyframe_median_ms": 0.0, "keyframe_mean_ms": 0.0, "keyframe_max_ms": 0.0}
    return {"keyframe_median_ms": float(np.median(a)), "keyframe_mean_ms": float(np.mean(a)),
            "keyframe_max_ms": float(np.max(a))}


