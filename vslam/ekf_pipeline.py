"""`vslam run --estimator ekf`: the same front-end (tracking and local mapping, no loop closing) feeding an EKF-SLAM
(`vslam.filter`) instead of the keyframe graph. Per frame the tracked map-point observations (ids, rectified
(u_l, v, u_r), the front-end's pixel noise per octave) and the front-end's frame-to-frame step (the control of the
odometry motion model) go to the filter; the filter's pose is the output. The front-end runs exactly as in the graph
pipeline (the filter only reads its results), so its own estimates are those of `vslam run --no-loop`.

Writes what the graph pipeline writes for a trajectory (trajectory.kitti.txt / .tum, frames.csv, config.yaml,
timing.json, summary.json, metrics and the report with the filter's 3-sigma position ellipses on its top view), and
pose_covariance.txt (per frame, the 6x6 pose covariance) and filter.csv (per frame: state size, updates, NIS).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vslam.config import Config
from vslam.datasets.base import DamagedFrame, Sequence
from vslam.errors import VslamError
from vslam.filter import EkfSlam, FrameUpdate, StereoObservations
from vslam.filter.consistency import nees, share_inside
from vslam.geometry.se3 import se3_inverse
from vslam.mapping.local_mapping import LocalMapping
from vslam.outputs import (
    RunRecord, StreamedFile, timing_summary, write_json_atomic, write_metrics,
)
from vslam.pipeline import (
    RunSummary, StopRequest, _summary_json, coasted_frame, prefetched, raise_if_ended, skipped_stop, start_run,
    stop_signal,
)
from vslam.tracking.tracker import TrackedFrame

__all__ = ["run_ekf_pipeline", "frame_observations", "CovarianceLog"]

FILTER_COLUMNS = ("frame", "timestamp", "state_dim", "landmarks", "known", "used", "gated", "new", "marginalised",
                  "nis", "nis_dof", "updates", "filter_ms")


def _observations(ids: np.ndarray, uv: np.ndarray, u_right: np.ndarray, valid: np.ndarray, far: np.ndarray,
                  octave: np.ndarray, scales: np.ndarray, pixel_sigma: float, disparity_sigma: float,
                  far_factor: float) -> StereoObservations:
    """StereoObservations with the front-end's noise: pixel_sigma and disparity_sigma px times the octave's scale,
    the disparity sigma of far points (the front-end's far flag) times far_factor (0: far points without u_r)."""
    s = scales[np.asarray(octave, np.int64)]
    far = np.asarray(far, bool)
    stereo = np.asarray(valid, bool) & np.isfinite(u_right) & (~far if far_factor <= 0 else True)
    return StereoObservations(np.asarray(ids, np.int64), np.asarray(uv, np.float64),
                              np.asarray(u_right, np.float64), pixel_sigma * s,
                              disparity_sigma * s * np.where(far, max(far_factor, 1.0), 1.0), stereo)


def frame_observations(tracked: TrackedFrame, mapping: LocalMapping, cfg: Config) -> StereoObservations:
    """The frame's measurements of map points: the tracked inliers (ids before this frame's compaction, if any),
    stereo where the right match is valid (far points with filter.far_disparity_factor times the disparity sigma,
    as the windowed BA weighs them). A keyframe's new points join the filter when they are first tracked, so only
    points the front-end could find again become landmarks."""
    fp = cfg.frontend
    sig, sig_d = fp.motion.pixel_sigma, fp.stereo.disparity_sigma_px
    f, d = tracked.inlier_feat, tracked.depth
    return _observations(tracked.inlier_ids, tracked.features.uv[f], d.u_right[f], d.valid[f], d.far[f],
                         tracked.features.octave[f], mapping.scales, sig, sig_d, cfg.filter.far_disparity_factor)


class CovarianceLog:
    """pose_covariance.txt: per frame its timestamp (s) and the 36 entries (row-major) of the 6x6 covariance of the
    pose's right perturbation T_w_c Exp(d), d = [rotation (rad), translation (m)] in the camera frame."""

    def __init__(self, out_dir: Path):
        self.path = out_dir / "pose_covariance.txt"
        self._file = StreamedFile(self.path)
        self._file.write("# timestamp_s c00 c01 ... c55: 6x6 covariance (row-major) of d in T_w_c Exp(d), "
                         "d = [rot_x rot_y rot_z (rad), t_x t_y t_z (m)], camera frame\n")

    def append(self, timestamp: float, P: np.ndarray) -> None:
        """Write one frame's covariance."""
        self._file.write(f"{timestamp:.17g} " + " ".join(f"{v:.9g}" for v in P.ravel()) + "\n")

    def close(self) -> None:
        """Close the file."""
        self._file.close()


def read_pose_covariances(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and covariances (N, 6, 6) from a pose_covariance.txt."""
    a = np.loadtxt(path, comments="#", ndmin=2)
    return a[:, 0], a[:, 1:].reshape(-1, 6, 6)


def run_ekf_pipeline(seq: Sequence, out_dir: str | Path, cfg: Config | None = None, stop: StopRequest | None = None,
                     overwrite: bool = True) -> RunSummary:
    """Run the front-end over `seq` feeding EKF-SLAM (config section `filter`), writing the trajectory, frames.csv,
    timing, config, summary, metrics with the report (ground truth), pose_covariance.txt and filter.csv. Damaged
    frames are skipped (the filter predicts through them); `stop` ends the run early (Interrupted raised after the
    outputs are written)."""
    cfg, out, n, times, tracker, mapping = start_run(seq, out_dir, cfg, overwrite)
    ekf: EkfSlam | None = None
    record = RunRecord(out, n, cfg.run.progress)
    covs = CovarianceLog(out)
    flog = StreamedFile(out / "filter.csv")
    flog.write(",".join(FILTER_COLUMNS) + "\n")
    frames = prefetched(seq, n, tracker.extract_ahead)
    filter_ms: list[float] = []
    updates: list[tuple[int, int, float]] = []
    cov_list: list[np.ndarray] = []
    prev_fe: np.ndarray | None = None  # the front-end's previous pose (the control is its step)
    prev_t: float | None = None
    interrupted = False
    stopped: VslamError | None = None
    t_start = time.perf_counter()
    try:
        for i, frame, pending, started in frames:
            if stop is not None and stop.requested:
                interrupted = True
                break
            damaged = isinstance(frame, DamagedFrame)
            if damaged:
                if cfg.run.strict:
                    stopped = frame
                    break
                record.skip(i, frame.reason, frame.path, str(frame))
                res, tracked = coasted_frame(i, tracker), None
            else:
                tracked = tracker.track(i, frame.left, frame.right, mapping.local_map(), pending)
                res = mapping.process(tracked)
                tracker.follow(res.motion)
            t = float(times[i])
            t0 = time.perf_counter()
            if ekf is None:
                ekf = EkfSlam(seq.camera, cfg.filter, res.pose)
            else:
                if res.motion is not None and res.motion.previous is not None:
                    prev_fe = res.motion.previous.move(prev_fe)  # the BA moved the previous frame
                ekf.predict(se3_inverse(prev_fe) @ res.pose, t - prev_t if prev_t is not None else 0.1)
            upd = ekf.update(frame_observations(tracked, mapping, cfg)) if tracked is not None else FrameUpdate()
            if mapping.last_remap is not None and not damaged:
                ekf.remap_ids(mapping.last_remap)  # this frame's compaction renumbered the map points
            ms = (time.perf_counter() - t0) * 1e3
            filter_ms.append(ms)
            updates.extend(upd.updates)
            prev_fe, prev_t = res.pose.copy(), t
            P = ekf.pose_covariance
            cov_list.append(ekf.position_covariance_world())
            covs.append(t, P)
            flog.write(",".join(str(v) for v in (
                i, f"{t:.17g}", len(ekf.P), ekf.n_landmarks, upd.n_known, upd.n_used, upd.n_gated, upd.n_new,
                upd.n_removed, f"{upd.nis:.6g}", upd.nis_dof, len(upd.updates), f"{ms:.3f}")) + "\n")
            record.append(t, res, ekf.T.copy(), started, len(mapping.log.keyframes))
            if damaged:
                stopped = skipped_stop(seq, record, n, cfg, i)
                if stopped is not None:
                    break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        frames.close()
        record.close()
        covs.close()
        flog.close()
        tracker.close()
        mapping.close()
    elapsed = time.perf_counter() - t_start
    summary = _finish(seq, out, cfg, mapping, record, filter_ms, updates, np.array(cov_list).reshape(-1, 3, 3),
                      elapsed, ekf, covs.path)
    summary.skipped = record.skipped
    summary.stopped = None if stopped is None else str(stopped)
    signum = stop_signal(stop)
    d = _summary_json(summary, tracker.n_lost, interrupted, signum)
    d.update(summary.filter)
    write_json_atomic(summary.paths["summary"], d)
    raise_if_ended(stopped, interrupted, signum)
    return summary


def _finish(seq: Sequence, out: Path, cfg: Config, mapping: LocalMapping, record: RunRecord, filter_ms: list[float],
            updates: list[tuple[int, int, float]], pos_cov: np.ndarray, elapsed: float, ekf: EkfSlam | None,
            cov_path: Path) -> RunSummary:
    """After the last frame: timing.json (with the filter's share), metrics and report (with the position
    ellipses), the filter's consistency against ground truth; returns the summary (summary.json: the caller)."""
    n = len(record.poses)
    paths = {"kitti": record.writer.kitti_path, "tum": record.writer.tum_path, "frames": record.frame_log.path,
             "config": out / "config.yaml", "pose_covariance": cov_path, "filter": out / "filter.csv"}
    timing = timing_summary(record.stage_ms, record.frame_ms)
    fm = np.asarray(filter_ms, dtype=np.float64)
    timing["filter"] = {"median_ms": float(np.median(fm)) if len(fm) else 0.0,
                        "mean_ms": float(np.mean(fm)) if len(fm) else 0.0,
                        "joseph_updates": len(updates),
                        "joseph_update_median_ms": float(np.median([u[2] for u in updates])) if updates else 0.0}
    paths["timing"] = write_json_atomic(out / "timing.json", timing)
    traj = record.trajectory()
    summary = RunSummary(out, n, len(mapping.log.keyframes), record.lost, timing["frame"]["median_ms"],
                         n / max(elapsed, 1e-9), paths, trajectory=traj, disparity_offset=mapping.offset.summary())
    paths["summary"] = out / "summary.json"
    info: dict = {"estimator": "ekf", "filter_motion": cfg.filter.motion, "max_landmarks": cfg.filter.max_landmarks,
                  "landmarks_end": 0 if ekf is None else ekf.n_landmarks,
                  "landmarks_marginalised": 0 if ekf is None else ekf.n_marginalised}
    if seq.ground_truth is not None and cfg.run.evaluate and n >= 3:
        summary.metrics, summary.metrics_sim3 = write_metrics(seq.ground_truth, traj, out, paths,
                                                              position_covariances=pos_cov)
        gt = seq.ground_truth
        if len(gt) >= n and np.allclose(gt.timestamps[:n], traj.timestamps):
            _, P = read_pose_covariances(cov_path)
            T_gt = se3_inverse(gt.poses[0]) @ gt.poses[:n]  # the filter's world is its first pose
            T_est = se3_inverse(traj.poses[0]) @ traj.poses
            e = nees(T_est[1:], T_gt[1:], P[1:n])
            info["nees"] = share_inside(e, 6)
            np.savetxt(out / "nees.txt", np.column_stack([traj.timestamps[1:], e]), fmt="%.9g",
                       header="timestamp_s NEES (6 dof) of the pose against the ground truth (both from frame 0)")
            paths["nees"] = out / "nees.txt"
    summary.filter = info
    return summary
