"""`vslam eval` end to end: format detection, association, outputs, user errors (exit status 2)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import data_path
from vslam.cli import main
from vslam.geometry.se3 import se3_exp
from vslam.geometry.so3 import rotmat_to_quat
from vslam.trajectory import Trajectory, read_kitti, write_kitti, write_tum


def test_eval_kitti_files_reproduce_reference_numbers(tmp_path, capsys):
    folder = data_path("trajectories")
    out = tmp_path / "orb"
    status = main(
        ["eval", str(folder / "KITTI_00_gt.txt"), str(folder / "KITTI_00_ORB.txt"), "--delta", "10",
         "--delta-unit", "m", "--legacy-path-pairs", "-o", str(out)]
    )
    assert status == 0
    printed = capsys.readouterr().out
    assert "rmse 1.303450 m" in printed and "0.6997 %" in printed
    m = json.loads((out / "metrics.json").read_text())
    assert m["ape"]["rmse"] == pytest.approx(1.3034497145650266, rel=1e-6)
    assert m["rpe"]["translation"]["rmse"] == pytest.approx(0.22626134329310163, rel=1e-6)
    assert m["association"]["method"] == "index"
    assert (out / "report.html").is_file() and (out / "report.md").is_file()


def test_eval_unequal_kitti_counts_is_a_clear_error(tmp_path, capsys):
    folder = data_path("trajectories")
    short = tmp_path / "short.txt"
    write_kitti(short, read_kitti(folder / "KITTI_00_ORB.txt").subset(np.arange(4000)))
    status = main(["eval", str(folder / "KITTI_00_gt.txt"), str(short), "-o", str(tmp_path / "o")])
    assert status == 2
    err = capsys.readouterr().err
    assert "4541 poses and the estimate 4000" in err and "Traceback" not in err


def _synthetic(n: int = 120) -> Trajectory:
    rng = np.random.default_rng(5)
    xi = np.cumsum(rng.normal(0, [0.01, 0.01, 0.01, 0.1, 0.1, 0.5], size=(n, 6)), axis=0)
    return Trajectory(1000.0 + np.arange(n) * 0.05, se3_exp(xi))


def _write_euroc_csv(path, traj: Trajectory) -> None:
    """A EuRoC ground-truth csv (t_ns, p, q_wxyz) written directly with numpy."""
    q = rotmat_to_quat(traj.rotations)
    rows = np.column_stack([np.round(traj.timestamps * 1e9), traj.positions, q[:, [3, 0, 1, 2]]])
    np.savetxt(path, rows, fmt=["%d"] + ["%.17g"] * 7, delimiter=",",
               header="timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []")


def test_eval_detects_tum_and_euroc_and_associates_by_time(tmp_path, capsys):
    gt = _synthetic()
    noisy = Trajectory(gt.timestamps[::2] + 0.002, gt.poses[::2] @ se3_exp(np.full(6, 1e-3)))
    _write_euroc_csv(tmp_path / "gt.csv", gt)
    write_tum(tmp_path / "est.txt", noisy)
    out = tmp_path / "o"
    assert main(["eval", str(tmp_path / "gt.csv"), str(tmp_path / "est.txt"), "--align", "sim3", "-o", str(out)]) == 0
    assert "(tum, 60 poses)" in capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["association"] == {"method": "timestamps", "n_gt": 120, "n_est": 60, "n_matched": 60,
                                "max_time_diff_s": 0.01}
    assert m["alignment"]["method"] == "sim3"
    assert "kitti" not in m  # 60 m of path: too short for the 100 m segments


def test_eval_rejects_times_for_timestamped_formats(tmp_path, capsys):
    gt = _synthetic(20)
    write_tum(tmp_path / "gt.txt", gt)
    (tmp_path / "t.txt").write_text("\n".join(str(t) for t in gt.timestamps))
    status = main(["eval", str(tmp_path / "gt.txt"), str(tmp_path / "gt.txt"), "--gt-times", str(tmp_path / "t.txt"),
                   "-o", str(tmp_path / "o")])
    assert status == 2
    assert "KITTI-format files only" in capsys.readouterr().err


def test_eval_missing_file_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "nope.txt"), str(tmp_path / "nope.txt"), "-o", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
