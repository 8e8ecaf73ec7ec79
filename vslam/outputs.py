"""What a run writes: as it goes, trajectories (KITTI and TUM, a line per frame) and the per-frame log (frames.csv:
status, keyframes, time, memory), each line written whole or not at all, kept by `RunRecord` with the stage times,
the progress bar, the skipped frames and the (rate-limited) warnings; at the end the timing summary (timing.json),
the map (map.ply, colmap/), the metrics and summary.json, each written under a temporary name and renamed, so no
output is ever half-written. `prepare_output_dir` checks the folder before a run (writable, no earlier results)."""

from __future__ import annotations

import csv
import io
import json
import os
import resource
import shutil
import sys
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from vslam.errors import VslamError
from vslam.evaluation.report import PLOTS
from vslam.geometry.so3 import rotmat_to_quat
from vslam.tracking.tracker import STAGES
from vslam.trajectory.core import Trajectory
from vslam.trajectory.io import write_trajectory

# What a run writes into its folder (the report's plots too): an earlier run's results are recognised by these.
RESULT_FILES = ("trajectory.kitti.txt", "trajectory.tum", "frames.csv", "config.yaml", "keyframes.g2o", "map.ply",
                "timing.json", "summary.json", "metrics.json", "metrics_sim3.json", "report.md", "report.html",
                "mesh.ply", "dense_points.ply", "dense.json", "mesh_view.png",
                "pose_covariance.txt", "filter.csv", "nees.txt",  # --estimator ekf
                *(f"{name}.png" for name in PLOTS))
RESULT_DIRS = ("colmap",)
PARTIAL = ".partial"  # infix of the temporary names outputs are written under before their rename


def output_error(path: Path, exc: OSError) -> VslamError:
    """The user error for an output that cannot be written (full disk, file-size limit, permissions)."""
    return VslamError(f"{path}: cannot write ({exc.strerror or exc}); free space on the disk or choose another output "
                      "folder with -o (the trajectory lines written so far are complete)")


def partial_path(path: Path) -> Path:
    """The temporary name `path` is written under before its rename: map.ply -> map.partial.ply (same suffix, so
    writers that choose the format by it still do)."""
    return path.with_name(f"{path.stem}{PARTIAL}{path.suffix}")


@contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside `path` to write (a file or a folder); renamed to `path` when the block ends
    without error (an existing `path` replaced), removed otherwise; an OSError becomes the user error naming `path`."""
    path = Path(path)
    tmp = partial_path(path)
    _remove(tmp)
    try:
        yield tmp
        if tmp.is_dir():
            _remove(path)
        os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        raise output_error(path, exc) from None
    except BaseException:
        _remove(tmp)
        raise


def write_text_atomic(path: Path, text: str) -> Path:
    """Write `text` to `path` through a temporary file and a rename; returns the path."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return path


def write_json_atomic(path: Path, obj: object) -> Path:
    """Write `obj` as indented JSON to `path` through a temporary file and a rename; returns the path."""
    return write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


def _remove(path: Path) -> None:
    """Delete a file or folder tree if it exists (a symlink is unlinked, not followed)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def prepare_output_dir(out: Path, overwrite: bool = False) -> Path:
    """Create the output folder `out` and check it can be written; VslamError when it cannot be a writable folder,
    or when it holds an earlier run's results and `overwrite` is False. With `overwrite` those results (the files of
    RESULT_FILES, colmap/ and leftover temporary files) are deleted first, so the folder holds only the new run's."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise VslamError(f"{out}: exists and is not a folder; choose another output folder with -o") from None
    except NotADirectoryError:
        raise VslamError(f"{out}: a parent of this path is a file, not a folder; choose another output folder with "
                         "-o") from None
    except OSError as exc:
        raise VslamError(f"{out}: cannot create the output folder ({exc.strerror}); choose another one with -o") \
            from None
    probe = out / f".vslam{PARTIAL}-probe"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise VslamError(f"{out}: output folder is not writable ({exc.strerror}); fix its permissions or choose "
                         "another one with -o") from None
    found = [n for n in RESULT_FILES + RESULT_DIRS if (out / n).exists()]
    if found and not overwrite:
        raise VslamError(
            f"{out}: holds the results of an earlier run ({', '.join(found[:4])}{', ...' if len(found) > 4 else ''}); "
            "pass --overwrite to replace them, or choose another output folder with -o"
        )
    if overwrite:
        for n in found:
            _remove(out / n)
        for p in out.glob(f"*{PARTIAL}*"):
            _remove(p)
    return out


class StreamedFile:
    """A text file written a line (or a few) at a time, each write whole or not at all: when the disk is full or a
    file-size limit is reached, what was written of the failed lines is cut off again, so the file stays valid."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise output_error(self.path, exc) from None
        self._size = 0

    def write(self, text: str) -> None:
        """Append `text` (complete lines); on an OSError the file is cut back to its previous end and the user
        error naming it is raised."""
        raw = text.encode()
        data = memoryview(raw)
        try:
            while data:
                n = os.write(self._fd, data)
                data = data[n:]
        except OSError as exc:
            try:
                os.ftruncate(self._fd, self._size)
            except OSError:
                pass
            raise output_error(self.path, exc) from None
        self._size += len(raw)

    @property
    def size(self) -> int:
        """Bytes written so far (whole writes only)."""
        return self._size

    def cut(self, size: int) -> None:
        """Cut the file back to `size` bytes (an earlier `size`): undo the writes since then."""
        try:
            os.ftruncate(self._fd, size)
            self._size = size
        except OSError as exc:
            raise output_error(self.path, exc) from None

    def close(self) -> None:
        """Close the file (again: nothing)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class TrajectoryWriter:
    """Appends one pose a line to trajectory.kitti.txt and trajectory.tum, each line written at once, so an
    interruption or a full disk leaves both files valid with the frames done."""

    def __init__(self, out_dir: Path):
        self.kitti_path = out_dir / "trajectory.kitti.txt"
        self.tum_path = out_dir / "trajectory.tum"
        self._kitti = StreamedFile(self.kitti_path)
        self._tum = StreamedFile(self.tum_path)

    def append(self, timestamp: float, T_w_c: np.ndarray) -> None:
        """Write pose T_w_c (4x4) at `timestamp` seconds in both formats."""
        q = rotmat_to_quat(T_w_c[:3, :3])
        row = np.concatenate([[timestamp], T_w_c[:3, 3], q])
        end = self._kitti.size
        self._kitti.write(" ".join(f"{v:.17g}" for v in T_w_c[:3, :].ravel()) + "\n")
        try:
            self._tum.write(" ".join(f"{v:.17g}" for v in row) + "\n")
        except VslamError:
            self._kitti.cut(end)  # both files keep the same frames
            raise

    def close(self) -> None:
        """Close both files."""
        self._kitti.close()
        self._tum.close()

    def rewrite(self, timestamps: np.ndarray, poses: np.ndarray) -> None:
        """Replace both (closed) files by poses (N, 4, 4) at timestamps (N,), atomically (temporary file + rename)."""
        traj = Trajectory(timestamps, poses)
        for path, fmt in ((self.kitti_path, "kitti"), (self.tum_path, "tum")):
            with atomic_output(path) as tmp:
                write_trajectory(tmp, traj, fmt)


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
    """frames.csv, a row per frame as it is processed (written at once): index, timestamp (s), status ('init', 'ok',
    'lost', or 'skipped' for a damaged frame), keyframe flag, keyframes in the map, matches and inliers, frame and
    loop-closing ms, resident memory (MB), then the ms of each timed stage (load wait, tracking's and local mapping's
    stages; 0 for a skipped frame), which the run report stacks."""

    STAGE_COLUMNS = tuple(f"{s}_ms" for s in ("load",) + STAGES)
    COLUMNS = ("frame", "timestamp", "status", "keyframe", "n_keyframes", "n_matches", "n_inliers", "frame_ms",
               "loop_ms", "rss_mb") + STAGE_COLUMNS

    def __init__(self, out_dir: Path):
        self.path = out_dir / "frames.csv"
        self._f = StreamedFile(self.path)
        self._row(self.COLUMNS)
        self._rss_every = 10  # /proc is read every 10th frame (and at keyframes); the other rows repeat it
        self._rss = resident_mb()

    def _row(self, values: tuple) -> None:
        """Write one csv row at once."""
        buf = io.StringIO()
        csv.writer(buf).writerow(values)
        self._f.write(buf.getvalue())

    def append(self, frame: int, timestamp: float, status: str, keyframe: bool, n_keyframes: int, n_matches: int,
               n_inliers: int, frame_ms: float, loop_ms: float, stage_ms: tuple[float, ...] = ()) -> None:
        """Write one frame's row; `stage_ms` in STAGE_COLUMNS order (missing ones written as 0)."""
        if keyframe or frame % self._rss_every == 0:
            self._rss = resident_mb()
        stages = tuple(stage_ms) + (0.0,) * (len(self.STAGE_COLUMNS) - len(stage_ms))
        self._row((frame, f"{timestamp:.6f}", status, int(keyframe), n_keyframes, n_matches, n_inliers,
                   f"{frame_ms:.2f}", f"{loop_ms:.2f}", f"{self._rss:.1f}", *(f"{v:.2f}" for v in stages)))

    def close(self) -> None:
        """Close the file."""
        self._f.close()


def read_frame_log(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of a frames.csv as arrays (numbers as float, status as str); the stage columns only when the file
    has them (runs before they were added lack them)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        header = reader.fieldnames or ()
    cols: dict[str, np.ndarray] = {}
    for name in FrameLog.COLUMNS:
        if name not in header and name in FrameLog.STAGE_COLUMNS:
            continue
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


class RateLimitedWarnings:
    """Warnings on stderr, at most `limit` of each kind; `flush` then prints how many more there were of each."""

    def __init__(self, write: Callable[[str], None], limit: int = 5):
        self._write = write
        self.limit = limit
        self.counts: dict[str, int] = {}

    def warn(self, kind: str, message: str) -> None:
        """Print `message` unless `limit` warnings of `kind` were printed already (then only count it)."""
        n = self.counts[kind] = self.counts.get(kind, 0) + 1
        if n <= self.limit:
            self._write(message)
        if n == self.limit:
            self._write(f"vslam: further {kind} warnings are counted, not shown")

    def flush(self) -> None:
        """Print the count of the warnings not shown, per kind."""
        for kind, n in self.counts.items():
            if n > self.limit:
                self._write(f"vslam: {n - self.limit} more {kind} warnings not shown ({n} in all)")
        self.counts = {k: min(n, self.limit) for k, n in self.counts.items()}


class RunRecord:
    """Per frame of a run: its trajectory line and frames.csv row, its load, stage and frame times, its pose and
    timestamp (kept for the final rewrite and evaluation), the lost and skipped frames with their (rate-limited)
    warnings, and the progress bar. Skipped frames are left out of the stage and frame times (nothing ran)."""

    def __init__(self, out_dir: Path, n_frames: int, progress: bool = True):
        self.writer = TrajectoryWriter(out_dir)
        self.frame_log = FrameLog(out_dir)
        self.stage_ms: dict[str, list[float]] = {s: [] for s in TIMED_STAGES}
        self.frame_ms: list[float] = []
        self.timestamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.lost: list[int] = []
        self.skipped: list[dict] = []  # per skipped frame: frame index, reason, file, message
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=n_frames, unit="frame", desc="vslam run", file=sys.stderr, dynamic_ncols=True)
        self.warnings = RateLimitedWarnings(self.warn)

    def append(self, timestamp: float, res, pose: np.ndarray, started: tuple[float, float], n_keyframes: int,
               loop_ms: float = 0.0, n_loops: int = 0) -> None:
        """Record frame `res` (a FrameResult) at `timestamp` s with its output pose T_w_c; `started` is the frame's
        (perf_counter start, ms waited for its images)."""
        t0, load_ms = started
        frame_ms = (time.perf_counter() - t0) * 1e3
        self.writer.append(timestamp, pose)
        skipped = res.status == "skipped"
        stages = () if skipped else (load_ms,) + tuple(res.timings.get(s, 0.0) for s in STAGES)
        self.frame_log.append(res.index, timestamp, res.status, res.is_keyframe, n_keyframes, res.n_matches,
                              res.n_inliers, frame_ms, loop_ms, stages)
        self.timestamps.append(timestamp)
        self.poses.append(pose)
        if not skipped:
            self.frame_ms.append(frame_ms)
            for s, ms in zip(TIMED_STAGES, stages):
                self.stage_ms[s].append(ms)
        if res.status == "lost":
            self.lost.append(res.index)
            self.warnings.warn("lost-frame", f"vslam: frame {res.index}: only {res.n_inliers} inliers of "
                               f"{res.n_matches} matches ({res.search} search); pose from the constant-velocity model")
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(kf=n_keyframes, inl=res.n_inliers, lost=len(self.lost), skipped=len(self.skipped),
                                 loops=n_loops, refresh=False)

    def skip(self, index: int, reason: str, path: Path | None, message: str) -> None:
        """Note frame `index` as skipped (damaged input: `reason`, the file at fault, the loader's message), with a
        rate-limited warning; its trajectory line and frames.csv row follow with `append`."""
        self.skipped.append({"frame": int(index), "reason": reason, "file": None if path is None else str(path),
                             "message": message})
        self.warnings.warn("skipped-frame", f"vslam: frame {index} skipped: {message}; pose from the "
                           "constant-velocity model")

    def warn(self, message: str) -> None:
        """Print a warning on stderr without breaking the progress bar."""
        if self.bar is not None:
            self.bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr)

    def close(self) -> None:
        """Close the streamed files and the progress bar; print the counts of the warnings not shown."""
        self.writer.close()
        self.frame_log.close()
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        self.warnings.flush()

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

        with atomic_output(out / "map.ply") as tmp:
            write_ply(tmp, points_w, np.repeat(grey[:, None], 3, axis=1))
        paths["map"] = out / "map.ply"
    if export_colmap:
        from vslam.export import write_colmap_model

        kf_poses = np.array([pose_of(kf) for kf in log.keyframes]).reshape(-1, 4, 4)
        names = [f"{kf.frame_index:06d}.png" for kf in log.keyframes]
        with atomic_output(out / "colmap") as tmp:
            write_colmap_model(tmp, camera, kf_poses, names, points_w, obs, colors=np.repeat(grey[:, None], 3, axis=1))
        paths["colmap"] = out / "colmap"
    return paths


def write_metrics(gt: Trajectory, traj: Trajectory, out: Path, paths: dict[str, Path],
                  position_covariances: np.ndarray | None = None) -> tuple[dict, dict]:
    """metrics.json + report (SE(3) alignment) and metrics_sim3.json, against the first len(traj) gt poses;
    returns both metric dicts and adds the files to `paths`. `position_covariances` (N, 3, 3) m^2, world frame of
    the estimate: 3-sigma ellipses on the report's top view (a filter's output)."""
    from vslam.evaluation import evaluate
    from vslam.viz.report_child import in_report_child

    if len(gt) != len(traj) and len(traj) < len(gt) and np.allclose(gt.timestamps[: len(traj)], traj.timestamps):
        gt = gt.subset(np.arange(len(traj)))
    metrics = evaluate(gt, traj, align="se3")
    metrics_sim3 = evaluate(gt, traj, align="sim3")
    # The report's files (metrics.json, plots, report.md/html) are written into a staging folder, then each renamed.
    stage = out / f"metrics{PARTIAL}"
    _remove(stage)
    try:
        stage.mkdir()
        # Through the report child of `vslam run` when there is one (matplotlib already imported there).
        written = in_report_child("write_results", stage, gt, traj, metrics, title="vslam run",
                                  position_covariances=position_covariances)
        for name, p in written.items():
            paths[name] = out / p.relative_to(stage)
            os.replace(p, paths[name])
    except OSError as exc:
        raise output_error(out / "metrics.json", exc) from None
    finally:
        _remove(stage)
    paths["metrics_sim3"] = write_json_atomic(out / "metrics_sim3.json", metrics_sim3)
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
