"""The SLAM pipeline: one front-end call per frame over a sequence, per-stage timing, results written as it goes."""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.config import Config, dump_config
from vslam.datasets.base import Sequence
from vslam.mapping.map import KeyframeLog
from vslam.mapping.local_mapping import STAGES, FrameResult, StereoOdometry
from vslam.mapping.keyframe_map import KeyframeMap
from vslam.loop.closing import LoopClosing, odometry_graph
from vslam.outputs import FrameLog, TrajectoryWriter, array_bytes, keyframe_stats, timing_summary
from vslam.trajectory.core import Trajectory

TIMED_STAGES = ("load",) + STAGES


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
    disparity_offset: dict = field(default_factory=dict)  # the front-end's disparity-offset state and windows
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
                       lp.max_iterations, lp.accept_weight, lp.events, lp.background)


def _warn(bar, message: str) -> None:
    """Print a warning on stderr without breaking the progress bar."""
    if bar is not None:
        bar.write(message, file=sys.stderr)
    else:
        print(message, file=sys.stderr)


def run_pipeline(seq: Sequence, out_dir: str | Path, cfg: Config | None = None) -> RunSummary:
    """Run the stereo front-end over `seq` with loop closure on its keyframes (unless run.loop_closure is off),
    writing trajectories, keyframe graph, map (PLY, COLMAP), timing, config and metrics."""
    cfg = cfg or Config()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    n = len(seq) if cfg.run.max_frames <= 0 else min(len(seq), cfg.run.max_frames)
    odometry = StereoOdometry(seq.camera, cfg.frontend)
    closing = make_loop_closing(cfg, seq.camera)
    kmap = KeyframeMap(cfg.loop.map_min_observations) if cfg.run.export_map or cfg.run.export_colmap else None
    writer = TrajectoryWriter(out)
    frame_log = FrameLog(out)
    stage_ms: dict[str, list[float]] = {s: [] for s in TIMED_STAGES}
    frame_ms: list[float] = []
    map_ms: list[float] = []  # per keyframe: collecting its map points for the exports
    timestamps, poses, lost = [], [], []
    bar = None
    if cfg.run.progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="frame", desc="vslam run", file=sys.stderr, dynamic_ncols=True)
    t_start = time.perf_counter()
    interrupted = False
    # The next stereo pair is read and decoded in a loader thread while this one is processed (image decoding
    # releases the GIL); "load" is then the time spent waiting for it.
    loader = ThreadPoolExecutor(max_workers=1)
    next_frame = loader.submit(seq.__getitem__, 0) if n else None
    try:
        for i in range(n):
            t0 = time.perf_counter()
            frame = next_frame.result()
            next_frame = loader.submit(seq.__getitem__, i + 1) if i + 1 < n else None
            t_load = (time.perf_counter() - t0) * 1e3
            res: FrameResult = odometry.process(i, frame.left, frame.right)
            pose = res.pose
            if res.is_keyframe and kmap is not None:
                t_map = time.perf_counter()
                kmap.add_keyframe(res.keyframe, frame.left)
                kmap.collect(odometry.log, odometry.points)
                map_ms.append((time.perf_counter() - t_map) * 1e3)
            if closing is not None:
                if res.is_keyframe:
                    closing.add_keyframe(res.keyframe, odometry.log, odometry.connected_keyframes(res.keyframe))
                # The pose in the loop-corrected world, with the corrections known now.
                ref = res.keyframe if res.is_keyframe else odometry.reference_keyframe
                pose = closing.add_frame(ref, res.pose)
            frame_ms.append((time.perf_counter() - t0) * 1e3)
            stage_ms["load"].append(t_load)
            for s in STAGES:
                stage_ms[s].append(res.timings.get(s, 0.0))
            writer.append(frame.timestamp, pose)
            loop_ms = closing.stats.keyframe_ms[-1] if closing is not None and res.is_keyframe else 0.0
            frame_log.append(i, frame.timestamp, res.status, res.is_keyframe, len(odometry.log.keyframes),
                             res.n_matches, res.n_inliers, frame_ms[-1], loop_ms)
            timestamps.append(frame.timestamp)
            poses.append(pose)
            if res.status == "lost":
                lost.append(i)
                _warn(bar, f"vslam: frame {i}: only {res.n_inliers} inliers of {res.n_matches} matches "
                           f"({res.search} search); pose from the constant-velocity model")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(kf=len(odometry.log.keyframes), inl=res.n_inliers, lost=len(lost),
                                loops=0 if closing is None else len(closing.loops), refresh=False)
    except KeyboardInterrupt:
        # Keep what was done: the remaining outputs are written for the frames processed, then re-raised.
        interrupted = True
    finally:
        loader.shutdown(wait=True, cancel_futures=True)
        writer.close()
        frame_log.close()
        odometry.close()
        if bar is not None:
            bar.close()
    n = len(poses)
    paths = {"kitti": writer.kitti_path, "tum": writer.tum_path, "frames": frame_log.path, "config": out / "config.yaml"}
    if closing is not None and not interrupted and n:
        closing.finish(odometry.log)
        if closing.loops:
            # Every frame again, with the final keyframe corrections (the streamed lines used earlier ones).
            poses = list(closing.frame_poses())
            writer.rewrite(np.array(timestamps), np.array(poses))
    elapsed = time.perf_counter() - t_start
    from vslam.backend import write_g2o

    paths["g2o"] = out / "keyframes.g2o"
    graph = keyframe_graph(odometry.log) if closing is None else closing.graph(odometry.log)
    write_g2o(paths["g2o"], graph)
    if kmap is not None and odometry.log.keyframes and not interrupted:
        kmap.collect(odometry.log, odometry.points)
        paths.update(_export_map(kmap, odometry.log, closing, seq, out, cfg))
    timing = timing_summary(stage_ms, frame_ms)
    # Per-keyframe stages outside the front-end (their time is inside the frame times above).
    if closing is not None:
        timing["loop_closing"] = dict(keyframe_stats(closing.stats.keyframe_ms),
                                      optimizations=closing.stats.n_optimizations,
                                      loop_events=closing.stats.n_events, unconfirmed_loops=closing.stats.n_dropped)
    if kmap is not None:
        timing["map_collection"] = keyframe_stats(map_ms)
    paths["timing"] = out / "timing.json"
    paths["timing"].write_text(json.dumps(timing, indent=2) + "\n")
    traj = Trajectory(np.array(timestamps), np.array(poses).reshape(-1, 4, 4))
    summary = RunSummary(
        out, n, len(odometry.log.keyframes), lost, timing["frame"]["median_ms"], n / max(elapsed, 1e-9), paths,
        trajectory=traj,
        n_loops=0 if closing is None else closing.stats.n_loops,
        n_loops_accepted=0 if closing is None else closing.stats.n_accepted,
        loops=[] if closing is None else closing.loop_report(odometry.log),
        disparity_offset=odometry.offset.summary(),
        memory=memory_report(odometry, closing, kmap),
    )
    paths["summary"] = out / "summary.json"
    if seq.ground_truth is not None and cfg.run.evaluate and n >= 3:
        _evaluate(seq.ground_truth, traj, out, summary)
    paths["summary"].write_text(json.dumps(_summary_json(summary, odometry.n_lost, interrupted), indent=2) + "\n")
    if interrupted:
        raise KeyboardInterrupt
    return summary


def _export_map(kmap: KeyframeMap, log: KeyframeLog, closing: LoopClosing | None, seq: Sequence, out: Path,
                cfg: Config) -> dict[str, Path]:
    """map.ply (map points, corrected world frame, grey colours) and the COLMAP model colmap/ of the keyframes."""
    def pose_of(kf):
        return kf.pose if closing is None else closing.keyframe_pose(kf.id, kf.pose)

    points_w, grey, obs = kmap.assemble(log, pose_of)
    paths: dict[str, Path] = {}
    if cfg.run.export_map:
        from vslam.export import write_ply

        paths["map"] = write_ply(out / "map.ply", points_w, np.repeat(grey[:, None], 3, axis=1))
    if cfg.run.export_colmap:
        from vslam.export import write_colmap_model

        kf_poses = np.array([pose_of(kf) for kf in log.keyframes]).reshape(-1, 4, 4)
        names = [f"{kf.frame_index:06d}.png" for kf in log.keyframes]
        write_colmap_model(out / "colmap", seq.camera, kf_poses, names, points_w, obs,
                           colors=np.repeat(grey[:, None], 3, axis=1))
        paths["colmap"] = out / "colmap"
    return paths


def _evaluate(gt: Trajectory, traj: Trajectory, out: Path, summary: RunSummary) -> None:
    """metrics.json + report (SE(3) alignment) and metrics_sim3.json, against the first len(traj) gt poses."""
    from vslam.evaluation import evaluate, write_results

    if len(gt) != len(traj) and len(traj) < len(gt) and np.allclose(gt.timestamps[: len(traj)], traj.timestamps):
        gt = gt.subset(np.arange(len(traj)))
    summary.metrics = evaluate(gt, traj, align="se3")
    summary.paths.update(write_results(out, gt, traj, summary.metrics, title="vslam run"))
    summary.metrics_sim3 = evaluate(gt, traj, align="sim3")
    summary.paths["metrics_sim3"] = out / "metrics_sim3.json"
    summary.paths["metrics_sim3"].write_text(json.dumps(summary.metrics_sim3, indent=2) + "\n")


def memory_report(odometry: StereoOdometry, closing: LoopClosing | None, kmap: KeyframeMap | None) -> dict:
    """MB of array memory held at the end of a run by the map points, the keyframes, loop closing (place database,
    per-frame records) and the export map, and their sum per keyframe in bytes."""
    parts = {"map_points": array_bytes(odometry.points), "keyframes": array_bytes(odometry.log),
             "loop_closing": array_bytes(closing) if closing is not None else 0,
             "map_export": array_bytes(kmap) if kmap is not None else 0}
    n_kf = max(1, len(odometry.log.keyframes))
    out = {f"{k}_mb": round(v / 1e6, 3) for k, v in parts.items()}
    out["bytes_per_keyframe"] = int(sum(parts.values()) / n_kf)
    return out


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


def ape_rmse(metrics: dict) -> float | None:
    """APE translation RMSE (m) from an evaluator metrics dict."""
    try:
        return float(metrics["ape"]["rmse"])
    except (KeyError, TypeError):
        return None
