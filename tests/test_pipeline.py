"""End-to-end `vslam run` on the real clips: accuracy against the README's targets (project evaluator, Umeyama
alignment as evo_ape -a), the output files, determinism and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from conftest import data_path, run_quietly
from vslam.config import Config, config_to_dict, load_config

KITTI_RAW = ("kitti_raw", "2011_09_26", "2011_09_26_drive_0001_sync")
KITTI_RAW_GT = ("kitti_raw", "ground_truth", "2011_09_26_drive_0001_sync.txt")
KITTI_S2 = ("kitti_odometry", "sequences", "S2")
EUROC = ("euroc", "V1_01_easy_micro")


def _run(seq_parts, out, gt_parts=None, max_frames=0):
    return run_quietly(data_path(*seq_parts), out, data_path(*gt_parts) if gt_parts else None, max_frames)


@pytest.fixture(scope="module")
def raw_run(tmp_path_factory):
    return _run(KITTI_RAW, tmp_path_factory.mktemp("raw"), KITTI_RAW_GT)


@pytest.fixture(scope="module")
def euroc_run(tmp_path_factory):
    return _run(EUROC, tmp_path_factory.mktemp("euroc"))


def _ape(path) -> float:
    return json.loads(path.read_text())["ape"]["rmse"]


@pytest.mark.slow
def test_kitti_raw_ape_se3_within_target(raw_run):
    """README target: APE SE(3) RMSE <= 0.10 m on drive 0001 (LIBVISO2 0.281 m, ORB-SLAM3 0.049 m)."""
    _, s = raw_run
    assert s.lost_frames == []
    assert _ape(s.out_dir / "metrics.json") <= 0.10


@pytest.mark.slow
def test_kitti_s2_ape_sim3_within_target(s2_run):
    """README target: APE Sim(3) RMSE <= 0.10 m on S2 (LIBVISO2 0.246 m, ORB-SLAM3 0.067 m)."""
    _, s = s2_run
    assert s.lost_frames == []
    assert _ape(s.out_dir / "metrics_sim3.json") <= 0.10


@pytest.mark.slow
def test_kitti_s2_ape_se3_better_than_both_peers(s2_run):
    """APE SE(3) RMSE on S2 below the better peer's (ORB-SLAM3 0.897 m, LIBVISO2 1.118 m; README table)."""
    _, s = s2_run
    assert _ape(s.out_dir / "metrics.json") < 0.897


@pytest.mark.slow
def test_kitti_s2_ape_se3_within_target(s2_run):
    """README target: APE SE(3) RMSE <= 0.50 m on S2 (LIBVISO2 1.118 m, ORB-SLAM3 0.897 m). Needs the disparity-offset
    self-calibration: without it the path comes out ~5 % long (0.82 m), like the peers' 6-7 %."""
    _, s = s2_run
    assert _ape(s.out_dir / "metrics.json") <= 0.50
    off = json.loads((s.out_dir / "summary.json").read_text())["disparity_offset"]
    assert off["sigma_px"] is not None and 0.3 < off["delta_px"] < 1.5


@pytest.mark.slow
def test_euroc_static_clip_does_not_move(euroc_run):
    """The drone is nearly static (ground truth: < 7 mm from its start): every estimated pose stays within 2 cm of
    the first. (Not the summed path length: the ground truth's own jitter sums to 2 cm over the clip.)"""
    seq, s = euroc_run
    p = s.trajectory.positions
    assert len(p) == len(seq)
    assert s.lost_frames == []
    assert np.linalg.norm(p - p[0], axis=1).max() < 0.02


@pytest.mark.slow
def test_output_files(raw_run):
    """Every output file exists and is consistent: one pose per frame, timing schema, g2o graph, config."""
    from vslam.backend import read_g2o
    from vslam.trajectory import read_kitti, read_tum

    seq, s = raw_run
    out = s.out_dir
    kitti, tum = read_kitti(out / "trajectory.kitti.txt"), read_tum(out / "trajectory.tum")
    assert len(kitti) == len(tum) == len(seq)
    np.testing.assert_allclose(kitti.poses, tum.poses, atol=1e-9)
    np.testing.assert_allclose(tum.timestamps, seq.timestamps(), atol=1e-6)
    np.testing.assert_allclose(kitti.poses[0], np.eye(4), atol=1e-12)

    timing = json.loads((out / "timing.json").read_text())
    assert set(timing["frame"]) == {"median_ms", "mean_ms"}
    assert set(timing["stages"]) == {"load", "orb", "stereo", "track", "ransac", "refine", "map", "ba"}
    assert all(v["median_ms"] >= 0 for v in timing["stages"].values())

    graph = read_g2o(out / "keyframes.g2o")
    assert graph.num_nodes == s.n_keyframes >= 2
    assert graph.num_edges == s.n_keyframes - 1
    e = graph.edges()
    info = e.information
    assert np.allclose(info, np.swapaxes(info, 1, 2))
    assert np.all(np.linalg.eigvalsh(info) > 0)
    # Information comes from each frame's refinement, not a constant.
    assert np.std(info[:, 3, 3]) > 0.05 * np.mean(info[:, 3, 3])
    # The edges chain the keyframe poses: Z_ij = X_i^-1 X_j.
    poses = graph.poses
    np.testing.assert_allclose(np.linalg.inv(poses[e.i]) @ poses[e.j], e.measurements, atol=1e-6)

    cfg_back = load_config(out / "config.yaml")
    assert config_to_dict(cfg_back) == yaml.safe_load((out / "config.yaml").read_text())
    assert (out / "report.md").exists() and (out / "metrics_sim3.json").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == len(seq) and summary["lost_frames"] == []


@pytest.mark.slow
def test_runs_are_deterministic(s2_run, tmp_path):
    """Same input and config give the same trajectory (RANSAC seeded from the config), whatever the timing of the
    local-mapping thread, through S2's disparity-offset adoptions (first one at keyframe 9)."""
    _, a = s2_run
    _, b = _run(KITTI_S2, tmp_path / "b")
    np.testing.assert_array_equal(a.trajectory.poses, b.trajectory.poses)


def test_cli_run_writes_results_and_reports_paths(tmp_path, capsys):
    """`vslam run SEQ -o OUT --max-frames 4 --no-loop` writes the files and prints where they are."""
    from vslam.cli import main

    seq = data_path(*KITTI_S2)
    out = tmp_path / "out"
    assert main(["run", str(seq), "-o", str(out), "--max-frames", "4", "--no-loop", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed
    assert len((out / "trajectory.kitti.txt").read_text().splitlines()) == 4
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["run"]["loop_closure"] is False and cfg["run"]["max_frames"] == 4
    assert (out / "keyframes.g2o").exists() and (out / "timing.json").exists()


def test_cli_run_user_errors(tmp_path, capsys):
    """A missing sequence or a bad config key is a one-line error with exit status 2."""
    from vslam.cli import main

    assert main(["run", str(tmp_path / "nope"), "-o", str(tmp_path / "o")]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("frontend:\n  features:\n    n_featurez: 10\n")
    seq = data_path(*KITTI_S2)
    assert main(["run", str(seq), "-o", str(tmp_path / "o"), "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "n_featurez" in err and "bad.yaml" in err


def test_interrupted_run_keeps_results(tmp_path):
    """Ctrl-C during a run: the frames done are in the trajectories, the graph, timing and summary are written."""
    from vslam.datasets import open_sequence
    from vslam.pipeline import run_pipeline

    seq = open_sequence(data_path(*KITTI_S2))
    real_load = seq.load

    def load(i):
        if i == 3:
            raise KeyboardInterrupt
        return real_load(i)

    seq.load = load
    cfg = Config()
    cfg.run.progress = False
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(seq, tmp_path, cfg)
    assert len((tmp_path / "trajectory.kitti.txt").read_text().splitlines()) == 3
    assert len((tmp_path / "trajectory.tum").read_text().splitlines()) == 3
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["frames"] == 3
    assert (tmp_path / "keyframes.g2o").exists() and (tmp_path / "timing.json").exists()
