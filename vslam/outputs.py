"""What a run writes: as it goes, trajectories (KITTI and TUM, a line per frame, flushed) and the per-frame log
(frames.csv: status, keyframes, time, memory), both kept by `RunRecord` with the stage times, the progress bar and
the lost-frame warnings; at the end the timing summary (timing.json), the map (map.ply, colmap/), the metrics and
summary.json."""

from __future__ import annotations

import csv
import json
import os
import resource
import sys
import time
import types
from pathlib import Path

import numpy as np

from vslam.geometry.so3 import rotmat_to_quat
from vslam.tracking.tracker import STAGES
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


TIMED_STAGES = ("load",) + STAGES


class RunRecord:
    """Per frame of a run: its trajectory line and frames.csv row, its load, stage and frame times, its pose and
    timestamp (kept for the final rewrite and evaluation), the lost-frame warning and the progress bar."""

    def __init__(self, out_dir: Path, n_frames: int, progress: bool = True):
        self.writer = TrajectoryWriter(out_dir)
        self.frame_log = FrameLog(out_dir)
        self.stage_ms: dict[str, list[float]] = {s: [] for s in TIMED_STAGES}
        self.frame_ms: list[float] = []
        self.timestamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.lost: list[int] = []
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=n_frames, unit="frame", desc="vslam run", file=sys.stderr, dynamic_ncols=True)

    def append(self, timestamp: float, res, pose: np.ndarray, started: tuple[float, float], n_keyframes: int,
               loop_ms: float = 0.0, n_loops: int = 0) -> None:
        """Record frame `res` (a FrameResult) at `timestamp` s with its output pose T_w_c; `started` is the frame's
        (perf_counter start, ms waited for its images)."""
        t0, load_ms = started
        self.frame_ms.append((time.perf_counter() - t0) * 1e3)
        self.stage_ms["load"].append(load_ms)
        for s in STAGES:
            self.stage_ms[s].append(res.timings.get(s, 0.0))
        self.writer.append(timestamp, pose)
        self.frame_log.append(res.index, timestamp, res.status, res.is_keyframe, n_keyframes, res.n_matches,
                              res.n_inliers, self.frame_ms[-1], loop_ms)
        self.timestamps.append(timestamp)
        self.poses.append(pose)
        if res.status == "lost":
            self.lost.append(res.index)
            self.warn(f"vslam: frame {res.index}: only {res.n_inliers} inliers of {res.n_matches} matches "
                      f"({res.search} search); pose from the constant-velocity model")
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(kf=n_keyframes, inl=res.n_inliers, lost=len(self.lost), loops=n_loops,
                                 refresh=False)

    def warn(self, message: str) -> None:
        """Print a warning on stderr without breaking the progress bar."""
        if self.bar is not None:
            self.bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr)

    def close(self) -> None:
        """Close the streamed files and the progress bar."""
        self.writer.close()
        self.frame_log.close()
        if self.bar is not None:
            self.bar.close()

    def trajectory(self) -> Trajectory:
        """The poses recorded so far (or rewritten by `rewrite`) as a Trajectory."""
        return Trajectory(np.array(self.timestamps), np.array(self.poses).reshape(-1, 4, 4))

    def rewrite(self, poses: np.ndarray) -> None:
        """Replace every frame's pose (N, 4, 4) in memory and in the (closed) trajectory files."""
        self.poses = list(poses)
        self.writer.rewrite(np.array(self.timestamps), np.array(self.poses))


def export_map(kmap, log, pose_of, camera, out: Path, export_ply: bool, export_colmap: bool) -> dict[str, Path]:
    """map.ply (map points in the world of pose_of(keyframe) -> T_w_kf, grey colours) and the COLMAP model colmap/
    of the keyframes, from a KeyframeMap and the KeyframeLog."""
    points_w, grey, obs = kmap.assemble(log, pose_of)
    paths: dict[str, Path] = {}
    if export_ply:
        from vslam.export import write_ply

        paths["map"] = write_ply(out / "map.ply", points_w, np.repeat(grey[:, None], 3, axis=1))
    if export_colmap:
        from vslam.export import write_colmap_model

        kf_poses = np.array([pose_of(kf) for kf in log.keyframes]).reshape(-1, 4, 4)
        names = [f"{kf.frame_index:06d}.png" for kf in log.keyframes]
        write_colmap_model(out / "colmap", camera, kf_poses, names, points_w, obs,
                           colors=np.repeat(grey[:, None], 3, axis=1))
        paths["colmap"] = out / "colmap"
    return paths


def write_metrics(gt: Trajectory, traj: Trajectory, out: Path, paths: dict[str, Path]) -> tuple[dict, dict]:
    """metrics.json + report (SE(3) alignment) and metrics_sim3.json, against the first len(traj) gt poses;
    returns both metric dicts and adds the files to `paths`."""
    from vslam.evaluation import evaluate, write_results

    if len(gt) != len(traj) and len(traj) < len(gt) and np.allclose(gt.timestamps[: len(traj)], traj.timestamps):
        gt = gt.subset(np.arange(len(traj)))
    metrics = evaluate(gt, traj, align="se3")
    paths.update(write_results(out, gt, traj, metrics, title="vslam run"))
    metrics_sim3 = evaluate(gt, traj, align="sim3")
    paths["metrics_sim3"] = out / "metrics_sim3.json"
    paths["metrics_sim3"].write_text(json.dumps(metrics_sim3, indent=2) + "\n")
    return metrics, metrics_sim3


def ape_rmse(metrics: dict) -> float | None:
    """APE translation RMSE (m) from an evaluator metrics dict."""
    try:
        return float(metrics["ape"]["rmse"])
    except (KeyError, TypeError):
        return None


def memory_report(points, log, closing=None, kmap=None) -> dict:
    """MB of array memory held at the end of a run by the map points, the keyframes (KeyframeLog), loop closing
    (place database, per-frame records) and the export map, and their sum per keyframe in bytes."""
    parts = {"map_points": array_bytes(points), "keyframes": array_bytes(log),
             "loop_closing": array_bytes(closing) if closing is not None else 0,
             "map_export": array_bytes(kmap) if kmap is not None else 0}
    n_kf = max(1, len(log.keyframes))
    out = {f"{k}_mb": round(v / 1e6, 3) for k, v in parts.items()}
    out["bytes_per_keyframe"] = int(sum(parts.values()) / n_kf)
    return out
