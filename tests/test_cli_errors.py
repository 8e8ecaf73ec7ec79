"""`vslam info` end to end: one JSON object on success, one-line message and exit status 2 on user errors."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT, data_path


def run_vslam(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vslam", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def assert_one_line_error(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("vslam: error: ")
    for f in fragments:
        assert f in lines[0]
    assert proc.stdout == ""


def test_info_missing_folder():
    proc = run_vslam("info", "/nonexistent")
    assert_one_line_error(proc, "/nonexistent", "not found")


def test_info_missing_folder_with_forced_format():
    assert_one_line_error(run_vslam("info", "/nonexistent", "--format", "kitti_raw"), "/nonexistent")


def test_info_calib_without_p1(tmp_path):
    seq = tmp_path / "seq"
    for d in ("image_0", "image_1"):
        (seq / d).mkdir(parents=True)
        cv2.imwrite(str(seq / d / "000000.png"), np.zeros((8, 8), np.uint8))
    (seq / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\n")
    assert_one_line_error(run_vslam("info", str(seq)), str(seq / "calib.txt"), "P1")


def test_info_kitti_odometry_json():
    path = data_path("kitti_odometry", "sequences", "S2")
    proc = run_vslam("info", str(path))
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert set(info) == {"format", "frames", "width", "height", "fx", "fy", "cx", "cy", "baseline_m",
                         "has_ground_truth", "duration_s"}
    assert info["format"] == "kitti_odometry" and info["frames"] == 51
    assert info["fx"] == pytest.approx(718.856) and info["baseline_m"] == pytest.approx(386.1448 / 718.856, rel=1e-12)
    assert info["has_ground_truth"] is True
    times = np.loadtxt(path / "times.txt")
    assert info["duration_s"] == pytest.approx(times[-1] - times[0])


def test_info_kitti_raw_with_gt_and_forced_format():
    drive = data_path("kitti_raw", "2011_09_26", "2011_09_26_drive_0001_sync")
    gt = data_path("kitti_raw", "ground_truth", "2011_09_26_drive_0001_sync.txt")
    proc = run_vslam("info", str(drive), "--format", "kitti_raw", "--gt", str(gt))
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["frames"] == 108 and info["has_ground_truth"] is True and info["width"] == 1242
    assert info["fx"] == pytest.approx(721.5377) and info["baseline_m"] == pytest.approx(387.5744 / 721.5377, rel=1e-12)
    proc = run_vslam("info", str(drive))
    assert json.loads(proc.stdout)["has_ground_truth"] is False
