"""The SLAM pipeline: per frame, tracking, local mapping and loop closing, one object each; results written as
it goes, then the final trajectory, keyframe graph, map, timing, metrics and summary.

A damaged frame (unreadable, truncated, wrong-size or unpaired image: `DamagedFrame` from the loader) is skipped:
its pose comes from the motion model as for a lost frame, it is listed in summary.json and frames.csv, and the run
goes on, unless run.strict or more than run.max_skipped_share of the frames are skipped (then it stops, writes
what it has, and raises the VslamError). A stop request (`StopRequest`: SIGINT / SIGTERM) ends the frame loop at
the next frame; the outputs are written for the frames done and `Interrupted` is raised.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.config import Config, check_config, dump_config
from vslam.datasets.base import DamagedFrame, Sequence, StereoFrame
from vslam.errors import VslamError
from vslam.loop.closing import LoopClosing, odometry_graph
from vslam.mapping.keyframe_map import KeyframeMap
from vslam.mapping.local_mapping import FrameResult, LocalMapping
from vslam.mapping.map import KeyframeLog
from vslam.outputs import (
    TIMED_STAGES, RunRecord, ape_rmse, atomic_output, export_map, keyframe_stats, memory_report, prepare_output_dir,
    timing_summary, write_json_atomic, write_metrics,
)
from vslam.trajectory.core import Trajectory
from vslam.tracking.tracker import MotionUpdate, PendingFeatures, Tracker

__all__ = ["RunSummary", "run_pipeline", "make_loop_closing", "keyframe_graph", "ape_rmse", "TIMED_STAGES",
           "StopRequest", "Interrupted"]


class Interrupted(KeyboardInterrupt):
    """A run ended early by signal `signum` (SIGINT: Ctrl-C, SIGTERM), after writing its outputs for the frames done;
    a KeyboardInterrupt, so callers that catch that one catch it too. The process exit status is 128 + signum."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopRequest:
    """SIGINT and SIGTERM while a run is in progress (a context manager; main thread only): the first one asks the
    frame loop to stop at the next frame, so the outputs are written for the frames done; a second one interrupts at
    once (KeyboardInterrupt: the files already renamed into place and the streamed lines stay valid)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def _handle(self, signum: int, _frame: object) -> None:
        """First signal: note it; a second one: interrupt now."""
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    @property
    def requested(self) -> bool:
        """True once a stop signal arrived."""
        return self.signum is not None


@dataclass
class RunSummary:
    """What a run produced: frame and keyframe counts, frames reported lost, speed, output paths, metrics."""

    out_dir: Path
    n_frames: int
    n_keyframes: int
    lost_frames: list[int]
    median_ms: float
    fps: float
    paths: dict[str, Path] = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)  # damaged frames skipped: frame, reason, file, message
    stopped: str | None = None  # why the run stopped before the last frame (None: it did not, or was interrupted)
    metrics: dict | None = None
    metrics_sim3: dict | None = None
    trajectory: Trajectory | None = None
    n_loops: int = 0  # verified loop edges added to the keyframe graph
    n_loops_accepted: int = 0  # of those, kept by the robust kernel (final weight >= loop.accept_weight)
    loops: list[dict] = field(default_factory=list)  # per loop edge: keyframes, frames, inliers, score, weight
    disparity_offset: dict = field(default_factory=dict)  # local mapping's disparity-offset state and windows
    memory: dict = field(default_factory=dict)  # MB held per structure at the end, and bytes per keyframe
    sequence: dict = field(default_factory=dict)  # path, format, camera: what `vslam mesh` re-opens
    keyframe_frames: list[int] = field(default_factory=list)  # frame index of each keyframe, in keyframe id order
    filter: dict = field(default_factory=dict)  # --estimator ekf: the filter's settings, landmarks, NEES / NIS


def keyframe_graph(log: KeyframeLog):
    """PoseGraph of the keyframes (first one fixed) and their odometry edges (information in [rot, trans] order)."""
    return odometry_graph(log, 1.0)


def make_loop_closing(cfg: Config, camera) -> LoopClosing | None:
    """The loop-closing stage from the config, or None when run.loop_closure is off (pure odometry)."""
    if not cfg.run.loop_closure:
        return None
    lp = cfg.loop
    from vslam.backend.kernels import KERNELS
    from vslam.errors import VslamError

    if lp.kernel not in KERNELS:
        raise VslamError(f"config loop.kernel = {lp.kernel!r}: choose one of {', '.join(KERNELS)}")
    if lp.solver not in ("gn", "lm"):
        raise VslamError(f"config loop.solver = {lp.solver!r}: choose 'gn' or 'lm'")
    return LoopClosing(camera, lp.detector, lp.kernel, lp.kernel_width, lp.odometry_information_scale, lp.solver,
                       lp.max_iterations, lp.accept_weight, lp.events, lp.background, lp.correct_map)


def prefetched(seq: Sequence, n: int, extract_ahead: Callable[[np.ndarray, np.ndarray], PendingFeatures | None]
               ) -> Iterator[tuple[int, StereoFrame | DamagedFrame, PendingFeatures | None, tuple[float, float]]]:
    """Frames 0..n-1 of `seq` with their features' extraction and (perf_counter at the frame's start, ms waited for
    it): the next stereo pair is read and decoded in a loader thread while this one is processed (image decoding
    releases the GIL), and the loader starts its feature extraction (`extract_ahead`) as soon as it is decoded. A
    frame whose images are damaged comes as the loader's DamagedFrame instead of a StereoFrame, with no features."""
    def load(i: int) -> tuple[StereoFrame | DamagedFrame, PendingFeatures | None]:
        try:
            frame = seq[i]
        except DamagedFrame as exc:
            return exc, None
        return frame, extract_ahead(frame.left, frame.right)

    loader = ThreadPoolExecutor(max_workers=1)
    next_frame = loader.submit(load, 0) if n else None
    try:
        for i in range(n):
            t0 = time.perf_counter()
            frame, pending = next_frame.result()
            next_frame = loader.submit(load, i + 1) if i + 1 < n else None
            yield i, frame, pending, (t0, (time.perf_counter() - t0) * 1e3)
    finally:
        loader.shutdown(wait=True, cancel_futures=True)  # the tracker's close() drops extractions not started


def coasted_frame(index: int, tracker: Tracker) -> FrameResult:
    """The result of a frame that could not be tracked at all (skipped): its pose T_w_c from the constant-velocity
    model, as a lost frame gets; the motion model steps on to it."""
    pose = tracker.pose @ tracker.velocity
    tracker.follow(MotionUpdate(pose, pose))
    return FrameResult(index, pose, "skipped")


def too_many_skipped(n_skipped: int, n_frames: int, share: float) -> bool:
    """True when n_skipped frames exceed `share` (0..1) of a run of n_frames."""
    return n_skipped > share * n_frames


def skipped_stop(seq: Sequence, record: RunRecord, n: int, cfg: Config, frame: int) -> VslamError | None:
    """The error that stops a run at `frame` once more than run.max_skipped_share of its n frames were skipped as
    damaged (None while fewer are)."""
    if not too_many_skipped(len(record.skipped), n, cfg.run.max_skipped_share):
        return None
    return VslamError(
        f"{seq.path}: {len(record.skipped)} of {n} frames are damaged and were skipped, more than "
        f"run.max_skipped_share = {cfg.run.max_skipped_share:g}; the run stopped at frame {frame} "
        "(summary.json lists the files): repair the recording, or raise the share with --max-skipped")


def stop_signal(stop: StopRequest | None) -> int | None:
    """The signal number that ended the run early (None: no signal)."""
    return stop.signum if stop is not None and stop.signum is not None else None


def raise_if_ended(stopped: VslamError | None, interrupted: bool, signum: int | None) -> None:
    """Re-raise, once the outputs are written, why the run ended early: the user error that stopped it, or the
    interruption (Interrupted for a signal, KeyboardInterrupt for Ctrl-C seen as an exception)."""
    if stopped is not None:
        raise stopped
    if interrupted:
        raise Interrupted(signum) if signum is not None else KeyboardInterrupt


def start_run(seq: Sequence, out_dir: str | Path, cfg: Config | None, overwrite: bool
              ) -> tuple[Config, Path, int, np.ndarray, Tracker, LocalMapping]:
    """What every estimator's run starts with: the checked config (written to config.yaml), the prepared output
    folder, the number of frames to run, their timestamps (s), and the front-end's tracker and local mapping."""
    cfg = cfg or Config()
    check_config(cfg)
    out = prepare_output_dir(Path(out_dir), overwrite)
    with atomic_output(out / "config.yaml") as tmp:
        dump_config(cfg, tmp)
    n = len(seq) if cfg.run.max_frames <= 0 else min(len(seq), cfg.run.max_frames)
    return cfg, out, n, seq.timestamps(), Tracker(seq.camera, cfg.frontend), LocalMapping(seq.camera, cfg.frontend)


def run_pipeline(seq: Sequence, out_dir: str | Path, cfg: Config | None = None, stop: StopRequest | None = None,
                 overwrite: bool = True, recorder=None) -> RunSummary:
    """Run tracking and local mapping over `seq` with loop closure on its keyframes (unless run.loop_closure is
    off), writing trajectories, keyframe graph, map (PLY, COLMAP), timing, config, metrics and report.html (and the
    dense mesh with run.dense). Damaged frames are skipped (see the module docstring); `stop` ends the run early on
    a signal (Interrupted raised after the outputs are written); an output folder holding an earlier run's results
    is refused unless `overwrite`; `recorder` (a `vslam.viz.rerun_log.RerunRecorder`, or None) logs every frame."""
    cfg, out, n, times, tracker, mapping = start_run(seq, out_dir, cfg, overwrite)
    closing = make_loop_closing(cfg, seq.camera)
    kmap = KeyframeMap(cfg.loop.map_min_observations) if cfg.run.export_map or cfg.run.export_colmap else None
    record = RunRecord(out, n, cfg.run.progress)
    frames = prefetched(seq, n, tracker.extract_ahead)
    unmapped: list[int] = []  # frames skipped before the first keyframe: not in loop closing's frame list
    t_start = time.perf_counter()
    interrupted = False
    stopped: VslamError | None = None
    if recorder is not None:
        recorder.start(seq.camera)
    try:
        for i, frame, pending, started in frames:
            if stop is not None and stop.requested:
                interrupted = True
                break
            if isinstance(frame, DamagedFrame):
                if cfg.run.strict:
                    stopped = frame
                    break
                record.skip(i, frame.reason, frame.path, str(frame))
                res = coasted_frame(i, tracker)
                if not mapping.log.keyframes:
                    unmapped.append(i)
                    pose = res.pose
                else:
                    pose = res.pose if closing is None else closing.process(res, mapping)
                record.append(float(times[i]), res, pose, started, len(mapping.log.keyframes), 0.0,
                              0 if closing is None else len(closing.loops))
                if recorder is not None:
                    recorder.frame(i, float(times[i]), None, pose)
                stopped = skipped_stop(seq, record, n, cfg, i)
                if stopped is not None:
                    break
                continue
            tracked = tracker.track(i, frame.left, frame.right, mapping.local_map(), pending)
            res = mapping.process(tracked)
            tracker.follow(res.motion)
            if kmap is not None and res.is_keyframe:
                kmap.add(res.keyframe, frame.left, mapping.log, mapping.points)
            pose = res.pose if closing is None else closing.process(res, mapping)
            loop_ms = closing.stats.keyframe_ms[-1] if closing is not None and res.is_keyframe else 0.0
            record.append(frame.timestamp, res, pose, started, len(mapping.log.keyframes), loop_ms,
                          0 if closing is None else len(closing.loops))
            if recorder is not None:
                recorder.frame(i, frame.timestamp, frame.left, pose, tracked, res, mapping, closing)
    except KeyboardInterrupt:
        # Keep what was done: the remaining outputs are written for the frames processed, then re-raised.
        interrupted = True
    finally:
        frames.close()
        record.close()
        tracker.close()
        mapping.close()
    partial = interrupted or stopped is not None
    summary = _finish(seq, out, cfg, mapping, closing, kmap, record, partial, time.perf_counter() - t_start, unmapped)
    summary.skipped = record.skipped
    summary.stopped = None if stopped is None else str(stopped)
    signum = stop_signal(stop)
    write_json_atomic(summary.paths["summary"], _summary_json(summary, tracker.n_lost, interrupted, signum))
    if recorder is not None:
        _finish_recording(recorder, record, mapping, closing, summary, cfg)
    if cfg.run.dense and not partial and summary.n_keyframes:
        from vslam.dense.run_mesh import mesh_run

        summary.paths.update(mesh_run(out, seq, cfg.dense, progress=cfg.run.progress))
    if cfg.run.report and summary.n_frames:
        from vslam.viz.report_child import write_report

        summary.paths["report_html"] = write_report(out)
    raise_if_ended(stopped, interrupted, signum)
    return summary


def _finish(seq: Sequence, out: Path, cfg: Config, mapping: LocalMapping, closing: LoopClosing | None,
            kmap: KeyframeMap | None, record: RunRecord, interrupted: bool, elapsed: float,
            unmapped: list[int]) -> RunSummary:
    """After the last frame: final loop closing (trajectory rewritten with it), keyframes.g2o, map exports,
    timing.json and metrics; returns the run's summary (summary.json is written by the caller). `unmapped`: frames
    skipped before the first keyframe, whose poses loop closing does not hold."""
    log = mapping.log
    n = len(record.poses)
    paths = {"kitti": record.writer.kitti_path, "tum": record.writer.tum_path, "frames": record.frame_log.path,
             "config": out / "config.yaml"}
    if closing is not None and not interrupted and n:
        closing.finish(log)
        if closing.loops:
            # Every frame again, with the final keyframe corrections (the streamed lines used earlier ones).
            poses = np.array(record.poses)
            mapped = np.setdiff1d(np.arange(n), np.asarray(unmapped, np.int64))
            poses[mapped] = closing.frame_poses()
            record.rewrite(poses)
    from vslam.backend import write_g2o

    paths["g2o"] = out / "keyframes.g2o"
    with atomic_output(paths["g2o"]) as tmp:
        write_g2o(tmp, keyframe_graph(log) if closing is None else closing.graph(log))
    if kmap is not None and log.keyframes and not interrupted:
        kmap.collect(log, mapping.points)

        def pose_of(kf):
            return kf.pose if closing is None else closing.keyframe_pose(kf.id, kf.pose)

        paths.update(export_map(kmap, log, pose_of, seq.camera, out, cfg.run.export_map, cfg.run.export_colmap))
    timing = timing_summary(record.stage_ms, record.frame_ms)
    # Per-keyframe stages outside tracking and local mapping (their time is inside the frame times above).
    if closing is not None:
        timing["loop_closing"] = dict(keyframe_stats(closing.stats.keyframe_ms),
                                      optimizations=closing.stats.n_optimizations,
                                      loop_events=closing.stats.n_events, unconfirmed_loops=closing.stats.n_dropped)
    if kmap is not None:
        timing["map_collection"] = keyframe_stats(kmap.keyframe_ms)
    paths["timing"] = write_json_atomic(out / "timing.json", timing)
    traj = record.trajectory()
    summary = RunSummary(
        out, n, len(log.keyframes), record.lost, timing["frame"]["median_ms"], n / max(elapsed, 1e-9), paths,
        trajectory=traj,
        n_loops=0 if closing is None else closing.stats.n_loops,
        n_loops_accepted=0 if closing is None else closing.stats.n_accepted,
        loops=[] if closing is None else closing.loop_report(log),
        disparity_offset=mapping.offset.summary(),
        memory=memory_report(mapping.points, log, closing, kmap),
        sequence=sequence_info(seq),
        keyframe_frames=[int(kf.frame_index) for kf in log.keyframes],
    )
    paths["summary"] = out / "summary.json"
    if seq.ground_truth is not None and cfg.run.evaluate and n >= 3:
        summary.metrics, summary.metrics_sim3 = write_metrics(seq.ground_truth, traj, out, paths)
    return summary


def _finish_recording(recorder, record: RunRecord, mapping: LocalMapping, closing: LoopClosing | None,
                      summary: RunSummary, cfg: Config) -> None:
    """The recording's end: the final corrected trajectory and the loop edges with their final weights."""
    kf_pos = np.array([(kf.pose if closing is None else closing.keyframe_pose(kf.id, kf.pose))[:3, 3]
                       for kf in mapping.log.keyframes]).reshape(-1, 3)
    poses = np.array(record.poses).reshape(-1, 4, 4)
    recorder.finish(max(len(poses) - 1, 0), poses, kf_pos, summary.loops, cfg.loop.accept_weight)
    recorder.close()


def sequence_info(seq: Sequence) -> dict:
    """What summary.json records of the input: absolute path, format, rectified camera (pixels, metres)."""
    return {"path": None if seq.path is None else str(Path(seq.path).resolve()), "format": seq.format,
            "camera": seq.camera.to_dict()}


def _summary_json(summary: RunSummary, n_lost: int, interrupted: bool, signum: int | None = None) -> dict:
    """summary.json content: counts, lost and skipped frames, why the run ended early (if it did), loops, memory."""
    d = {
        "frames": summary.n_frames,
        "interrupted": interrupted,
        "signal": None if signum is None else signal.Signals(signum).name,
        "stopped": summary.stopped,
        "keyframes": summary.n_keyframes,
        "lost_frames": summary.lost_frames,
        "n_lost": n_lost,
        "skipped_frames": summary.skipped,
        "n_skipped": len(summary.skipped),
        "median_ms": summary.median_ms,
        "fps": summary.fps,
        "n_loops": summary.n_loops,
        "n_loops_accepted": summary.n_loops_accepted,
        "loops": summary.loops,
        "disparity_offset": summary.disparity_offset,
        "memory": summary.memory,
        "sequence": summary.sequence,
        "keyframe_frames": summary.keyframe_frames,
    }
    for key, m in (("ape_se3_rmse_m", summary.metrics), ("ape_sim3_rmse_m", summary.metrics_sim3)):
        if m is not None:
            d[key] = ape_rmse(m)
    return d
