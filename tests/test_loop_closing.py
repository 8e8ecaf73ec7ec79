"""Loop closing in `vslam run` on the built-in sample (200 frames driving once round a block; frames 184-199
revisit frames 0-16): loops only at the true revisit, less drift than pure odometry, and the exported graph,
trajectories, map and COLMAP model are consistent and readable by GTSAM, Open3D and pycolmap."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import run_quietly
from vslam.config import Config, dump_config, load_config
from vslam.errors import VslamError
from vslam.geometry.se3 import se3_inverse, se3_log

SAMPLE = Path(__file__).resolve().parents[1] / "sequences" / "sample"


def _run(out: Path, loop_closure: bool):
    return run_quietly(SAMPLE, out, loop_closure=loop_closure)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The full sample, once with loop closure (default) and once without."""
    seq, with_loop = _run(tmp_path_factory.mktemp("loop"), True)
    _, without = _run(tmp_path_factory.mktemp("noloop"), False)
    return seq, with_loop, without


def _ape(summary) -> float:
    return json.loads((summary.out_dir / "metrics.json").read_text())["ape"]["rmse"]


@pytest.mark.slow
def test_loops_only_at_the_true_revisit(runs):
    """Every loop edge joins an end-of-loop frame (>= 150) to a start frame (<= 20) that ground truth puts within
    6 m, and its relative pose agrees with ground truth (< 0.15 m, < 0.5 deg): no false loop anywhere else.
    (Ground-truth distance < 2 m would reject correct ones: frame 178 sees frame 0's facades from 4.2 m behind,
    frame 180 frame 3's from 5.1 m.)"""
    seq, s, _ = runs
    gt = seq.ground_truth.poses
    assert s.n_loops == len(s.loops) >= 3
    for loop in s.loops:
        fi, fj = loop["frame_i"], loop["frame_j"]
        assert fi <= 20 and fj >= 150, loop
        assert np.linalg.norm(gt[fi][:3, 3] - gt[fj][:3, 3]) < 6.0, loop
    assert s.n_loops_accepted == s.n_loops
    # The stored edges against ground truth, from the written graph.
    from vslam.backend import read_g2o

    graph = read_g2o(s.out_dir / "keyframes.g2o")
    e = graph.edges()
    frame_of = {(lp["kf_i"], lp["kf_j"]): (lp["frame_i"], lp["frame_j"]) for lp in s.loops}
    ids = np.asarray(graph.node_ids)
    for a, b, Z in zip(ids[e.i[e.is_loop]], ids[e.j[e.is_loop]], e.measurements[e.is_loop]):
        fi, fj = frame_of[(int(a), int(b))]
        err = se3_log(se3_inverse(se3_inverse(gt[fi]) @ gt[fj]) @ Z)
        assert np.degrees(np.linalg.norm(err[:3])) < 0.5 and np.linalg.norm(err[3:]) < 0.15


@pytest.mark.slow
def test_loop_closure_lowers_ape(runs):
    """APE SE(3) RMSE with loop closure below pure odometry's and below 0.10 m (measured 0.056 m vs 0.179 m)."""
    _, s, s0 = runs
    assert s0.n_loops == 0
    assert _ape(s) < _ape(s0)
    assert _ape(s) < 0.10


@pytest.mark.slow
def test_end_of_loop_drift_shrinks(runs):
    """Last frame's position error vs ground truth: measured 0.07 m with loops, 0.80 m without."""
    seq, s, s0 = runs
    gt_last = seq.ground_truth.poses[-1][:3, 3]
    drift = np.linalg.norm(s.trajectory.poses[-1][:3, 3] - gt_last)
    drift0 = np.linalg.norm(s0.trajectory.poses[-1][:3, 3] - gt_last)
    assert drift < 0.5 * drift0
    assert drift < 0.2


@pytest.mark.slow
def test_trajectory_files_hold_the_final_corrected_poses(runs):
    """The rewritten KITTI/TUM files equal the returned trajectory; keyframe frames sit on the g2o's vertices."""
    from vslam.backend import read_g2o
    from vslam.trajectory import read_kitti, read_tum

    seq, s, _ = runs
    kitti, tum = read_kitti(s.out_dir / "trajectory.kitti.txt"), read_tum(s.out_dir / "trajectory.tum")
    assert len(kitti) == len(tum) == len(seq)
    np.testing.assert_allclose(kitti.poses, s.trajectory.poses, atol=1e-9)
    np.testing.assert_allclose(tum.poses, s.trajectory.poses, atol=1e-6)
    assert not any(p.name.endswith(".tmp") for p in s.out_dir.iterdir())
    graph = read_g2o(s.out_dir / "keyframes.g2o")
    frames = {lp["kf_j"]: lp["frame_j"] for lp in s.loops}
    for kf_id, frame in frames.items():
        np.testing.assert_allclose(graph.pose(kf_id), s.trajectory.poses[frame], atol=1e-6)


@pytest.mark.slow
def test_g2o_has_loop_edges_readable_by_gtsam(runs):
    """keyframes.g2o: odometry chain plus the loop edges as EDGE_SE3:QUAT lines, read by gtsam.readG2o; GTSAM's
    error of that graph at the file's (optimised) poses is below its error at the odometry poses."""
    import gtsam

    _, s, s0 = runs
    path = s.out_dir / "keyframes.g2o"
    edges = [line.split() for line in path.read_text().splitlines() if line.startswith("EDGE_SE3:QUAT")]
    non_consecutive = [e for e in edges if abs(int(e[2]) - int(e[1])) > 1]
    assert len(edges) == s.n_keyframes - 1 + s.n_loops
    assert len(non_consecutive) == s.n_loops
    graph, initial = gtsam.readG2o(str(path), True)
    assert graph.size() == len(edges) and initial.size() == s.n_keyframes
    odo_graph, odo_initial = gtsam.readG2o(str(s0.out_dir / "keyframes.g2o"), True)
    assert odo_graph.size() == s0.n_keyframes - 1
    # The optimised poses explain the loop edges far better than the odometry poses would.
    at_odometry = gtsam.Values()
    for key in initial.keys():
        at_odometry.insert(key, odo_initial.atPose3(key))
    assert graph.error(initial) < 0.1 * graph.error(at_odometry)


@pytest.mark.slow
def test_map_ply_and_colmap_model(runs):
    """map.ply is read by Open3D; the COLMAP model (pycolmap) has the keyframes and the same points, with a mean
    reprojection error below 1.5 px (points, poses and observations agree)."""
    import open3d as o3d
    import pycolmap

    seq, s, _ = runs
    cloud = o3d.io.read_point_cloud(str(s.out_dir / "map.ply"))
    pts = np.asarray(cloud.points)
    assert len(pts) > 1000 and cloud.has_colors()
    # The sample's world: facades of a 50 x 38 m outer ring around the start; the camera 1.6 m above the road.
    centre = seq.ground_truth.positions.mean(axis=0)
    assert np.percentile(np.abs(pts - centre), 99, axis=0).max() < 40.0
    rec = pycolmap.Reconstruction(str(s.out_dir / "colmap"))
    assert rec.num_images() == s.n_keyframes
    assert rec.num_points3D() == len(pts)
    stored = rec.compute_mean_reprojection_error()  # the per-point errors the model carries
    rec.update_point_3d_errors()  # COLMAP's own recomputation from the written poses, camera and tracks
    assert stored < 1.5 and abs(rec.compute_mean_reprojection_error() - stored) < 1e-6  # measured 0.57 px


def test_loop_section_in_config_round_trips(tmp_path):
    """config.yaml carries the loop section (detector settings included) and loads back equal."""
    cfg = Config()
    cfg.loop.kernel = "cauchy"
    cfg.loop.detector.min_inliers = 55
    dump_config(cfg, tmp_path / "c.yaml")
    back = load_config(tmp_path / "c.yaml")
    assert back.loop.kernel == "cauchy" and back.loop.detector.min_inliers == 55
    assert back.loop == cfg.loop


def test_bad_loop_kernel_is_a_user_error(tmp_path):
    """An unknown loop.kernel is a VslamError naming the setting, before any frame is processed."""
    from vslam.datasets import open_sequence
    from vslam.pipeline import run_pipeline

    cfg = Config()
    cfg.run.progress = False
    cfg.loop.kernel = "dcss"
    with pytest.raises(VslamError, match="loop.kernel"):
        run_pipeline(open_sequence(SAMPLE), tmp_path, cfg)


def _synthetic_log(n: int, drift_deg_per_kf: float):
    """A keyframe log driving a circle of n keyframes (radius 10 m, camera yaw about -y), odometry drifting in yaw;
    returns (log, ground-truth poses (n, 4, 4))."""
    from vslam.tracking.features import Features
    from vslam.mapping.map import Keyframe, KeyframeLog
    from vslam.tracking.stereo_matching import StereoDepth
    from vslam.geometry.se3 import se3_exp

    step = se3_exp(np.array([0.0, 2 * np.pi / n, 0.0, 0.0, 0.0, 2 * np.pi * 10 / n]))
    bias = se3_exp(np.array([0.0, np.radians(drift_deg_per_kf), 0.0, 0.0, 0.0, 0.0]))
    gt, odo = [np.eye(4)], [np.eye(4)]
    for _ in range(n - 1):
        gt.append(gt[-1] @ step)
        odo.append(odo[-1] @ step @ bias)
    empty = StereoDepth(*(np.zeros(0) for _ in range(4)), np.zeros(0, bool), np.zeros(0, bool))
    log = KeyframeLog()
    info = np.diag([1e4, 1e4, 1e4, 1e2, 1e2, 1e2])
    for k, T in enumerate(odo):
        log.keyframes.append(Keyframe(k, 3 * k, T.copy(), Features.empty(), empty, np.zeros(0, np.int64)))
        if k:
            log.edges.append((k - 1, k, info))
    return log, np.array(gt)


def test_loop_correction_on_a_synthetic_circle():
    """A drifting circle closed by one exact loop edge (last keyframe vs the first): the optimised keyframes move
    towards ground truth, and every frame follows its reference keyframe, T_w_f = T_w_kf_corr T_kf_odo^-1 T_f_odo."""
    from vslam.geometry.camera import StereoCamera
    from vslam.geometry.se3 import se3_exp
    from vslam.loop import LoopConfig, LoopConstraint
    from vslam.loop.closing import LoopClosing

    n = 40
    log, gt = _synthetic_log(n, drift_deg_per_kf=0.2)
    cam = StereoCamera(400.0, 400.0, 320.0, 100.0, 0.5, 640, 200)
    lc = LoopClosing(cam, LoopConfig(), kernel="dcs", kernel_width=3.0, odometry_information_scale=1.0)
    between = se3_exp(np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.1]))
    frames_odo = []
    for kf in log.keyframes:  # two frames per keyframe: the keyframe itself and one slightly after it
        for off in (np.eye(4), between):
            frames_odo.append(kf.pose @ off)
            assert np.allclose(lc.add_frame(kf, frames_odo[-1]), frames_odo[-1])  # no loop yet: odometry
    Z = se3_inverse(gt[0]) @ gt[-1]
    lc.loops.append(LoopConstraint(0, n - 1, Z, np.eye(6) * 1e4, 100, 1.0))
    lc.optimize(log)
    corrected = np.array([lc.corrected[k] for k in range(n)])
    err_before = np.linalg.norm(np.array([kf.pose for kf in log.keyframes])[:, :3, 3] - gt[:, :3, 3], axis=1)
    err_after = np.linalg.norm(corrected[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err_after[-1] < 0.05 * err_before[-1]
    assert err_after.max() < 0.2 * err_before.max()
    np.testing.assert_allclose(corrected[0], np.eye(4), atol=1e-12)  # gauge: first keyframe fixed
    assert lc.stats.n_accepted == 1
    poses = lc.frame_poses()
    for f, T in enumerate(poses):
        k = f // 2
        expected = corrected[k] @ se3_inverse(log.keyframes[k].pose) @ frames_odo[f]
        np.testing.assert_allclose(T, expected, atol=1e-9)


def test_a_false_loop_is_rejected_by_the_kernel():
    """A loop edge contradicting the odometry by 5 m gets a near-zero DCS weight and leaves the poses in place."""
    from vslam.geometry.camera import StereoCamera
    from vslam.geometry.se3 import se3_exp
    from vslam.loop import LoopConfig, LoopConstraint
    from vslam.loop.closing import LoopClosing

    log, _ = _synthetic_log(40, drift_deg_per_kf=0.0)
    cam = StereoCamera(400.0, 400.0, 320.0, 100.0, 0.5, 640, 200)
    lc = LoopClosing(cam, LoopConfig(), kernel="dcs", kernel_width=3.0, odometry_information_scale=1.0)
    odo = np.array([kf.pose for kf in log.keyframes])
    wrong = se3_inverse(odo[5]) @ odo[30] @ se3_exp(np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.0]))
    lc.loops.append(LoopConstraint(5, 30, wrong, np.eye(6) * 1e2, 60, 0.9))
    lc.optimize(log)
    corrected = np.array([lc.corrected[k] for k in range(40)])
    assert lc.stats.n_accepted == 0
    assert np.abs(corrected[:, :3, 3] - odo[:, :3, 3]).max() < 0.05
