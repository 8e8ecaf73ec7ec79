"""The SLAM pipeline: per frame, tracking, local mapping and loop closing, one object each; results written as
it goes, then the final trajectory, keyframe graph, map, timing, metrics and summary."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.config import Config, dump_config
from vslam.datasets.base import Sequence, StereoFrame
from vslam.loop.closing import LoopClosing, odometry_graph
from vslam.mapping.keyframe_map import KeyframeMap
from vslam.mapping.local_mapping import LocalMapping
from vslam.mapping.map import KeyframeLog
from vslam.outputs import (
    TIMED_STAGES, RunRecord, ape_rmse, export_map, keyframe_stats, memory_report, timing_summary, write_metrics,
)
from vslam.trajectory.core import Trajectory
from vslam.tracking.tracker import Tracker

__all__ = ["RunSummary", "run_pipeline", "make_loop_closing", "keyframe_graph", "ape_rmse", "TIMED_STAGES"]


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
    metrics: dict | None = None
    metrics_sim3: dict | None = None
    trajectory: Trajectory | None = None
    n_loops: int = 0  # verified loop edges added to the keyframe graph
    n_loops_accepted: int = 0  # of those, kept by the robust kernel (final weight >= loop.accept_weight)
    loops: list[dict] = field(default_factory=list)  # per loop edge: keyframes, frames, inliers, score, weight
    disparity_offset: dict = field(default_factory=dict)  # local mapping's disparity-offset state and windows
    memory: dict = field(default_factory=dict)  # MB held per structure at the end, and bytes per keyframe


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


def prefetched(seq: Sequence, n: int) -> Iterator[tuple[int, StereoFrame, tuple[float, float]]]:
    """Frames 0..n-1 of `seq` with (perf_counter at the frame's start, ms waited for it): the next stereo pair is
    read and decoded in a loader thread while this one is processed (image decoding releases the GIL)."""
    loader = ThreadPoolExecutor(max_workers=1)
    try:
        next_frame = loader.submit(seq.__getitem__, 0) if n else None
        for i in range(n):
            t0 = time.perf_counter()
            frame = next_frame.result()
            next_frame = loader.submit(seq.__getitem__, i + 1) if i + 1 < n else None
            yield i, frame, (t0, (time.perf_counter() - t0) * 1e3)
    finally:
        loader.shutdown(wait=True, cancel_futures=True)


def run_pipeline(seq: Sequence, out_dir: str | Path, cfg: Config | None = None) -> RunSummary:
    """Run tracking and local mapping over `seq` with loop closure on its keyframes (unless run.loop_closure is
    off), writing trajectories, keyframe graph, map (PLY, COLMAP), timing, config and metrics."""
    cfg = cfg or Config()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    n = len(seq) if cfg.run.max_frames <= 0 else min(len(seq), cfg.run.max_frames)
    tracker = Tracker(seq.camera, cfg.frontend)
    mapping = LocalMapping(seq.camera, cfg.frontend)
    closing = make_loop_closing(cfg, seq.camera)
    kmap = KeyframeMap(cfg.loop.map_min_observations) if cfg.run.export_map or cfg.run.export_colmap else None
    record = RunRecord(out, n, cfg.run.progress)
    frames = prefetched(seq, n)
    t_start = time.perf_counter()
    interrupted = False
    try:
        for i, frame, started in frames:
            tracked = tracker.track(i, frame.left, frame.right, mapping.local_map())
            res = mapping.process(tracked)
            tracker.follow(res.motion)
            if kmap is not None and res.is_keyframe:
                kmap.add(res.keyframe, frame.left, mapping.log, mapping.points)
            pose = res.pose if closing is None else closing.process(res, mapping)
            loop_ms = closing.stats.keyframe_ms[-1] if closing is not None and res.is_keyframe else 0.0
            record.append(frame.timestamp, res, pose, started, len(mapping.log.keyframes), loop_ms,
                          0 if closing is None else len(closing.loops))
    except KeyboardInterrupt:
        # Keep what was done: the remaining outputs are written for the frames processed, then re-raised.
        interrupted = True
    finally:
        frames.close()
        record.close()
        tracker.close()
        mapping.close()
    summary = _finish(seq, out, cfg, mapping, closing, kmap, record, interrupted, time.perf_counter() - t_start)
    paths = summary.paths
    paths["summary"].write_text(json.dumps(_summary_json(summary, tracker.n_lost, interrupted), indent=2) + "\n")
    if interrupted:
        raise KeyboardInterrupt
    return summary


def _finish(seq: Sequence, out: Path, cfg: Config, mapping: LocalMapping, closing: LoopClosing | None,
            kmap: KeyframeMap | None, record: RunRecord, interrupted: bool, elapsed: float) -> RunSummary:
    """After the last frame: final loop closing (trajectory rewritten with it), keyframes.g2o, map exports,
    timing.json and metrics; returns the run's summary (summary.json is written by the caller)."""
    log = mapping.log
    n = len(record.poses)
    paths = {"kitti": record.writer.kitti_path, "tum": record.writer.tum_path, "frames": record.frame_log.path,
             "config": out / "config.yaml"}
    if closing is not None and not interrupted and n:
        closing.finish(log)
        if closing.loops:
            # Every frame again, with the final keyframe corrections (the streamed lines used earlier ones).
            record.rewrite(closing.frame_poses())
    from vslam.backend import write_g2o

    paths["g2o"] = out / "keyframes.g2o"
    write_g2o(paths["g2o"], keyframe_graph(log) if closing is None else closing.graph(log))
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
    paths["timing"] = out / "timing.json"
    paths["timing"].write_text(json.dumps(timing, indent=2) + "\n")
    traj = record.trajectory()
    summary = RunSummary(
        out, n, len(log.keyframes), record.lost, timing["frame"]["median_ms"], n / max(elapsed, 1e-9), paths,
        trajectory=traj,
        n_loops=0 if closing is None else closing.stats.n_loops,
        n_loops_accepted=0 if closing is None else closing.stats.n_accepted,
        loops=[] if closing is None else closing.loop_report(log),
        disparity_offset=mapping.offset.summary(),
        memory=memory_report(mapping.points, log, closing, kmap),
    )
    paths["summary"] = out / "summary.json"
    if seq.ground_truth is not None and cfg.run.evaluate and n >= 3:
        summary.metrics, summary.metrics_sim3 = write_metrics(seq.ground_truth, traj, out, paths)
    return summary


def _summary_json(summary: RunSummary, n_lost: int, interrupted: bool) -> dict:
    d = {
        "frames": summary.n_frames,
        "interrupted": interrupted,
        "keyframes": summary.n_keyframes,
        "lost_frames": summary.lost_frames,
        "n_lost": n_lost,
        "median_ms": summary.median_ms,
        "fps": summary.fps,
        "n_loops": summary.n_loops,
        "n_loops_accepted": summary.n_loops_accepted,
        "loops": summary.loops,
        "disparity_offset": summary.disparity_offset,
        "memory": summary.memory,
    }
    for key, m in (("ape_se3_rmse_m", summary.metrics), ("ape_sim3_rmse_m", summary.metrics_sim3)):
        if m is not None:
            d[key] = ape_rmse(m)
    return d
