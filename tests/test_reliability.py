"""Issue 16, end to end: a recording with damaged frames runs through (skipped frames, --strict, the skip limit),
every input is checked before the run (one-line errors, exit 2), outputs are never half-written (full disk,
unwritable folder, earlier results), and SIGTERM / Ctrl-C leave valid partial outputs and no child process.

Damaged recordings are views built on the fly in a tmp dir: symlinks to the good frames, a cut-off copy of the
damaged ones (nothing is copied into the repository)."""

from __future__ import annotations

import json
import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import ROOT, data_path

sys.path.insert(0, str(ROOT / "scripts"))
from sigterm_kills import kill_run_at_frame  # noqa: E402  (one copy of the kill loop and its /proc helpers)

SAMPLE = ROOT / "sequences" / "sample" / "sequences" / "00"
S2 = ("kitti_odometry", "sequences", "S2")


def damaged_view(src: Path, dst: Path, damage: dict[int, str], gt: Path | None = None) -> Path:
    """A KITTI-odometry view dst/sequences/00 of sequence folder `src` (image_0, image_1, calib.txt, times.txt) with
    frames damaged as `damage` says: 'truncate' (both images cut to 40 % of their bytes), 'truncate_left',
    'no_right' (the right image left out), 'wrong_size' (a smaller left image); other frames are symlinks."""
    seq = dst / "sequences" / "00"
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for f in sorted((src / cam).glob("*.png")):
            i = int(f.stem)
            kind = damage.get(i)
            out = seq / cam / f.name
            if kind in ("truncate", "truncate_left") and (cam == "image_0" or kind == "truncate"):
                data = f.read_bytes()
                out.write_bytes(data[: int(0.4 * len(data))])
            elif kind == "no_right" and cam == "image_1":
                continue
            elif kind == "wrong_size" and cam == "image_0":
                cv2.imwrite(str(out), np.zeros((32, 64), np.uint8))
            else:
                out.symlink_to(f)
    for name in ("calib.txt", "times.txt"):
        (seq / name).symlink_to(src / name)
    if gt is not None:
        (dst / "poses").mkdir()
        (dst / "poses" / "00.txt").symlink_to(gt)
    return seq


def vslam(*args: str, cwd: Path = ROOT, **kw) -> subprocess.CompletedProcess:
    """`python -m vslam ARGS` in a child process (this tree first on the path)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    return subprocess.run([sys.executable, "-m", "vslam", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env=env, **kw)


def one_line_error(stderr: str) -> str:
    """The last stderr line, checked to be vslam's one-line error (no traceback)."""
    assert "Traceback" not in stderr, stderr
    line = stderr.strip().splitlines()[-1]
    assert line.startswith("vslam: error: "), stderr
    return line


def run_main(args: list[str], capsys) -> tuple[int, str]:
    """(exit status, stderr) of `vslam ARGS` run in this process."""
    from vslam.cli import main

    rc = main(args)
    return rc, capsys.readouterr().err


def read_outputs(out: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    """(summary.json, KITTI poses, TUM rows) of a run folder, each parsed (so: valid)."""
    from vslam.trajectory import read_kitti, read_tum

    summary = json.loads((out / "summary.json").read_text())
    kitti = read_kitti(out / "trajectory.kitti.txt")
    tum = read_tum(out / "trajectory.tum")
    assert len(kitti) == len(tum)
    return summary, kitti.poses, tum.poses


# ----------------------------------------------------------------------------------------------------------------
# Damaged frames


@pytest.mark.slow
def test_truncated_frame_is_skipped_and_the_run_goes_on(s2_run, tmp_path, capsys):
    """The issue's clip: S2 (51 frames) with frame 20 truncated in both cameras (a copy interrupted mid-file):
    exit 0, 51 poses, every output, frame 20 listed with its reason, APE within 10 % of the undamaged run with the
    same (default) config (project evaluator, SE(3) and Sim(3) alignment)."""
    src = data_path(*S2)
    bad = damaged_view(src, tmp_path / "view", {20: "truncate"}, src.parent.parent / "poses" / "S2.txt")
    out = tmp_path / "out"
    rc, err = run_main(["run", str(bad), "-o", str(out), "--no-progress"], capsys)
    assert rc == 0, err
    assert "frame 20 skipped" in err and "truncated" in err
    summary, poses, _ = read_outputs(out)
    assert len(poses) == summary["frames"] == 51
    assert summary["n_skipped"] == 1 and summary["stopped"] is None and summary["interrupted"] is False
    (skip,) = summary["skipped_frames"]
    assert skip["frame"] == 20 and skip["reason"] == "truncated" and skip["file"].endswith("image_0/000020.png")
    from vslam.outputs import read_frame_log

    status = read_frame_log(out / "frames.csv")["status"]
    assert status[20] == "skipped" and list(status).count("skipped") == 1 and status[21] == "ok"
    for name in ("keyframes.g2o", "map.ply", "colmap", "timing.json", "config.yaml", "metrics.json",
                 "metrics_sim3.json", "report.md"):
        assert (out / name).exists(), name
    assert not list(out.glob("*.partial*"))
    _, good = s2_run
    for name, metrics in (("metrics.json", good.metrics), ("metrics_sim3.json", good.metrics_sim3)):
        ape_bad = json.loads((out / name).read_text())["ape"]["rmse"]
        assert ape_bad <= 1.10 * metrics["ape"]["rmse"], (name, ape_bad, metrics["ape"]["rmse"])


def test_strict_stops_at_the_first_damaged_frame(tmp_path, capsys):
    """--strict: exit 2 at the damaged frame 6 with the file named; the 6 frames done are written, summary says
    why."""
    view = damaged_view(SAMPLE, tmp_path / "view", {6: "truncate"})
    out = tmp_path / "out"
    rc, err = run_main(["run", str(view), "-o", str(out), "--no-progress", "--no-loop", "--strict",
                        "--max-frames", "12"], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert "000006.png" in line and "truncated" in line
    summary, poses, _ = read_outputs(out)
    assert len(poses) == summary["frames"] == 6 and "000006.png" in summary["stopped"]
    assert (out / "keyframes.g2o").exists()


def test_more_damaged_frames_than_the_share_stop_the_run(tmp_path, capsys):
    """Frames 3, 5 and 7 of 30 damaged (three kinds) with --max-skipped 0.09: the third skip exceeds 9 % of 30 and
    stops the run with exit 2 and the reason; each skip is listed with its own reason."""
    view = damaged_view(SAMPLE, tmp_path / "view", {3: "truncate_left", 5: "no_right", 7: "wrong_size"})
    out = tmp_path / "out"
    rc, err = run_main(["run", str(view), "-o", str(out), "--no-progress", "--no-loop", "--max-frames", "30",
                        "--max-skipped", "0.09"], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert "3 of 30 frames are damaged" in line and "--max-skipped" in line
    summary, poses, _ = read_outputs(out)
    assert len(poses) == summary["frames"] == 8
    assert [(d["frame"], d["reason"]) for d in summary["skipped_frames"]] == \
        [(3, "truncated"), (5, "missing partner"), (7, "wrong size")]
    assert "max_skipped_share" in summary["stopped"]


def test_six_damaged_frames_in_a_row_are_coasted_through(tmp_path, capsys):
    """Frames 10-15 of the sample truncated (0.6 s without images): the prediction after the gap puts map points
    behind the camera; tracking ignores them and recovers, exit 0 with every frame's pose, the six listed."""
    view = damaged_view(SAMPLE, tmp_path / "view", {k: "truncate" for k in range(10, 16)})
    out = tmp_path / "out"
    rc, _ = run_main(["run", str(view), "-o", str(out), "--no-progress", "--no-loop", "--max-frames", "40"], capsys)
    assert rc == 0
    summary, poses, _ = read_outputs(out)
    assert len(poses) == 40 and [d["frame"] for d in summary["skipped_frames"]] == list(range(10, 16))
    assert np.all(np.isfinite(poses))


def test_leading_damaged_frames_with_loop_closing(tmp_path, capsys):
    """Frames 0 and 1 damaged (no map yet): they keep the first pose (identity), the run goes on with loop closing
    and its final rewrite of every frame; warnings are rate-limited (5 shown, then a count)."""
    damage = {0: "truncate", 1: "no_right", **{k: "truncate_left" for k in (10, 11, 12, 20, 21, 30)}}
    view = damaged_view(SAMPLE, tmp_path / "view", damage)
    out = tmp_path / "out"
    rc, err = run_main(["run", str(view), "-o", str(out), "--no-progress", "--max-frames", "40"], capsys)
    assert rc == 0, err
    summary, poses, _ = read_outputs(out)
    assert len(poses) == 40 and summary["n_skipped"] == 8
    np.testing.assert_allclose(poses[:3], np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-12)
    assert err.count("skipped: ") == 5 and "3 more skipped-frame warnings not shown (8 in all)" in err
    assert np.all(np.isfinite(poses))


# ----------------------------------------------------------------------------------------------------------------
# Inputs checked before the run starts


def _fake_kitti(root: Path, n: int = 3, calib: str | None = None, times: str | None = None) -> Path:
    """A tiny KITTI odometry sequence (64x48 noise images) with the given calib.txt and times.txt texts."""
    rng = np.random.default_rng(0)
    for cam in ("image_0", "image_1"):
        (root / cam).mkdir(parents=True)
        for i in range(n):
            cv2.imwrite(str(root / cam / f"{i:06d}.png"), rng.integers(0, 255, (48, 64), dtype=np.uint8))
    p0 = "50 0 32 0 0 50 24 0 0 0 1 0"
    (root / "calib.txt").write_text(calib if calib is not None else f"P0: {p0}\nP1: 50 0 32 -25 0 50 24 0 0 0 1 0\n")
    if times is not None:
        (root / "times.txt").write_text(times)
    return root


P1_OK = "P1: 50 0 32 -25 0 50 24 0 0 0 1 0\n"
INPUT_CASES = {
    "calib NaN": (dict(calib="P0: 50 0 32 0 0 nan 24 0 0 0 1 0\n" + P1_OK), "calib.txt", "NaN"),
    "zero focal length": (dict(calib="P0: 0 0 32 0 0 50 24 0 0 0 1 0\n" + P1_OK), "calib.txt", "focal length"),
    "zero baseline": (dict(calib="P0: 50 0 32 0 0 50 24 0 0 0 1 0\nP1: 50 0 32 0 0 50 24 0 0 0 1 0\n"),
                      "calib.txt", "baseline"),
    "negative baseline": (dict(calib="P0: 50 0 32 0 0 50 24 0 0 0 1 0\nP1: 50 0 32 25 0 50 24 0 0 0 1 0\n"),
                          "calib.txt", "baseline"),
    "calibration of another image size": (dict(calib="P0: 700 0 607 0 0 700 185 0 0 0 1 0\n"
                                               "P1: 700 0 607 -380 0 700 185 0 0 0 1 0\n"),
                                          "calib.txt", "outside the 64x48 images"),
    "times not increasing": (dict(times="0.0\n0.2\n0.1\n"), "times.txt", "must increase"),
    "times count": (dict(times="0.0\n0.1\n"), "times.txt", "2 timestamps but there are 3 frames"),
}


@pytest.mark.parametrize("case", list(INPUT_CASES))
def test_bad_sequence_input_is_a_one_line_error(case, tmp_path, capsys):
    kwargs, file, fragment = INPUT_CASES[case]
    seq = _fake_kitti(tmp_path / "seq", **kwargs)
    rc, err = run_main(["run", str(seq), "-o", str(tmp_path / "out"), "--no-progress"], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert str(seq / file) in line and fragment in line, line
    assert not (tmp_path / "out").exists()  # checked before anything is written


def test_ground_truth_that_does_not_match(tmp_path, capsys):
    """A KITTI ground truth with another pose count, a TUM one on another clock or going back in time."""
    seq = _fake_kitti(tmp_path / "seq", times="0.0\n0.1\n0.2\n")
    cases = {
        "count.txt": ("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2, "2 poses but the sequence has 3 frames"),
        "clock.tum": ("".join(f"{100 + 0.1 * i} 0 0 0 0 0 0 1\n" for i in range(3)), "same clock"),
        "back.tum": ("0.0 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", "must increase"),
    }
    for name, (text, fragment) in cases.items():
        gt = tmp_path / name
        gt.write_text(text)
        rc, err = run_main(["run", str(seq), "-o", str(tmp_path / "out"), "--gt", str(gt)], capsys)
        assert rc == 2
        line = one_line_error(err)
        assert str(gt) in line and fragment in line, line


@pytest.mark.parametrize("setting,value,fragment", [
    ("frontend:\n  features:\n    n_features: 0\n", None, "'frontend.features.n_features' = 0 is out of range"),
    ("frontend:\n  motion:\n    ransac_reproj_px: -1.5\n", None, "must be above 0"),
    ("frontend:\n  stereo:\n    max_hamming: -3\n", None, "'frontend.stereo.max_hamming' = -3"),
    ("run:\n  max_skipped_share: 1.5\n", None, "at most 1"),
    ("loop:\n  kernel_width: .nan\n", None, "not a finite number"),
])
def test_config_value_out_of_range(setting, value, fragment, tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(setting)
    rc, err = run_main(["run", str(SAMPLE), "-o", str(tmp_path / "out"), "--config", str(cfg)], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert str(cfg) in line and fragment in line, line


def test_image_size_differs_from_the_calibration(tmp_path, capsys):
    """A folder whose calib.yaml is for 752x480 images holding 64x48 ones."""
    import yaml

    folder = tmp_path / "f"
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True)
        cv2.imwrite(str(folder / side / "0000.png"), np.zeros((48, 64), np.uint8))
    K = [[458.0, 0, 367.0], [0, 457.0, 248.0], [0, 0, 1]]
    (folder / "calib.yaml").write_text(yaml.safe_dump({"image_size": [752, 480], "left": {"K": K}, "right": {"K": K},
                                                        "R": np.eye(3).tolist(), "T": [-0.11, 0, 0]}))
    rc, err = run_main(["run", str(folder), "-o", str(tmp_path / "out")], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert "64x48" in line and "752x480" in line and str(folder / "calib.yaml") in line


# ----------------------------------------------------------------------------------------------------------------
# Outputs


def test_output_folder_that_cannot_be_one(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out, fragment in (("/dev/null/out", "not a folder"), (str(blocker), "not a folder"),
                          (str(blocker / "sub"), "not a folder")):
        rc, err = run_main(["run", str(SAMPLE), "-o", out, "--max-frames", "2"], capsys)
        assert rc == 2
        line = one_line_error(err)
        assert out in line and fragment in line, line


def test_earlier_results_are_refused_unless_overwrite(tmp_path, capsys):
    """A folder holding a run's results is refused; with --overwrite the old results are deleted first, so a
    shorter run (2 frames: no metrics) does not leave the old metrics beside its own trajectory."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")  # not a result: the folder is usable
    base = ["run", str(SAMPLE), "-o", str(out), "--no-loop", "--no-progress"]
    assert run_main(base + ["--max-frames", "3"], capsys)[0] == 0
    assert (out / "metrics.json").exists()
    rc, err = run_main(base + ["--max-frames", "2"], capsys)
    assert rc == 2
    assert "earlier run" in one_line_error(err) and "--overwrite" in err
    assert len((out / "trajectory.kitti.txt").read_text().splitlines()) == 3  # untouched
    rc, err = run_main(base + ["--max-frames", "2", "--overwrite"], capsys)
    assert rc == 0, err
    assert len((out / "trajectory.kitti.txt").read_text().splitlines()) == 2
    assert not (out / "metrics.json").exists() and not (out / "top_view.png").exists()
    assert (out / "notes.txt").read_text() == "mine" and (out / "summary.json").exists()


def test_full_disk_keeps_the_trajectories_valid(tmp_path):
    """A file-size limit (as a full disk) hit while the trajectory streams: exit 2 naming the file, both trajectory
    files parse and hold the same frames, frames.csv too, no temporary files left."""
    out = tmp_path / "out"
    limit = 5000

    def limit_file_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = vslam("run", str(SAMPLE), "-o", str(out), "--no-progress", "--no-loop", preexec_fn=limit_file_size)
    assert proc.returncode == 2, proc.stderr
    line = one_line_error(proc.stderr)
    assert str(out / "trajectory.kitti.txt") in line and "File too large" in line
    from vslam.outputs import read_frame_log
    from vslam.trajectory import read_kitti, read_tum

    kitti, tum = read_kitti(out / "trajectory.kitti.txt"), read_tum(out / "trajectory.tum")
    assert 10 < len(kitti) == len(tum) < 200
    assert len(read_frame_log(out / "frames.csv")["frame"]) == len(kitti)
    assert (out / "trajectory.kitti.txt").stat().st_size <= limit
    assert not list(out.glob("*.partial*"))


def test_atomic_output_keeps_the_old_file_on_failure(tmp_path):
    from vslam.errors import VslamError
    from vslam.outputs import atomic_output, write_json_atomic

    path = write_json_atomic(tmp_path / "summary.json", {"frames": 1})
    with pytest.raises(RuntimeError):
        with atomic_output(path) as tmp:
            tmp.write_text('{"fra')
            raise RuntimeError("killed mid-write")
    assert json.loads(path.read_text()) == {"frames": 1} and sorted(os.listdir(tmp_path)) == ["summary.json"]
    with pytest.raises(VslamError, match="cannot write"):
        with atomic_output(tmp_path / "gone" / "x.json") as tmp:
            tmp.write_text("{}")


# ----------------------------------------------------------------------------------------------------------------
# Signals


@pytest.mark.parametrize("sig,status", [(signal.SIGTERM, 143), (signal.SIGTERM, 143), (signal.SIGINT, 130)],
                         ids=["SIGTERM-a", "SIGTERM-b", "SIGINT"])
def test_signal_at_a_random_frame_leaves_valid_outputs(sig, status, tmp_path):
    """A real signal to a real `vslam run` at a random frame: exit 128 + signal, trajectory, summary (interrupted)
    and keyframe graph of the frames done, all valid; the bundle-adjustment child is gone."""
    from vslam.backend import read_g2o

    frame = random.Random().randint(3, 30)
    out = tmp_path / "out"
    rc, alive, _, err = kill_run_at_frame(SAMPLE, out, frame, sig)
    assert rc == status, (frame, err)
    assert alive == []
    summary, poses, _ = read_outputs(out)
    assert summary["interrupted"] is True and summary["signal"] == signal.Signals(sig).name
    assert len(poses) == summary["frames"] >= frame
    graph = read_g2o(out / "keyframes.g2o")
    assert graph.num_nodes == summary["keyframes"] >= 1
    assert json.loads((out / "timing.json").read_text())["frames"] == summary["frames"]
    assert "interrupted" in err and "Traceback" not in err
    assert not list(out.glob("*.partial*"))
