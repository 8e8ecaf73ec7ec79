"""`vslam batch` and `vslam leaderboard` (issue 17): a LocalCluster run of a small plan over the built-in sample
(two configurations) gives the trajectories `vslam run` gives, identical with one and two workers; a job that
raises and a job whose worker is killed are reported while the others finish; --resume re-runs only what is
missing; a time-out stops a run and is reported; the leaderboard of existing run folders holds the evaluator's
numbers (APE checked against evo) and peers' rows (the stored LIBVISO2 / ORB-SLAM3 trajectories against the
reference numbers of ../shared/data/README.md, measured with evo)."""

from __future__ import annotations

import csv
import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, data_path

pytest.importorskip("distributed", reason="vslam batch needs the [batch] extra (dask[distributed])")

from vslam.batch.engine import run_batch  # noqa: E402
from vslam.batch.job import Job, run_job  # noqa: E402
from vslam.batch.plan import load_plan  # noqa: E402
from vslam.errors import VslamError  # noqa: E402

SAMPLE = ROOT / "sequences" / "sample"
FRAMES = 8
DOOMED = "doomed"  # the sequence whose jobs kill their worker process


def killing_job(job: Job, out_root: str, single_core: bool = True, overwrite: bool = False,
                batch_id: str = "") -> dict:
    """run_job, except that the jobs of sequence DOOMED kill the worker process running them (SIGKILL)."""
    if job.sequence.name == DOOMED:
        os.kill(os.getpid(), signal.SIGKILL)
    return run_job(job, out_root, single_core, overwrite, batch_id)


def _plan(tmp: Path) -> Path:
    """A plan: the sample, an empty folder (its jobs raise) and the sample again as DOOMED, two configurations."""
    (tmp / "empty").mkdir(exist_ok=True)
    plan = tmp / "plan.yaml"
    plan.write_text(
        "sequences:\n"
        f"  - {SAMPLE}\n"
        "  - empty\n"
        f"  - {{path: {SAMPLE}, name: {DOOMED}}}\n"
        "configs:\n"
        "  default: {}\n"
        "  fewer: {overrides: {frontend.features.n_features: 1000, run.loop_closure: false}}\n"
        f"overrides: {{run.max_frames: {FRAMES}}}\n")
    return plan


@pytest.fixture(scope="module")
def batches(tmp_path_factory):
    """(plan, {workers: (OUT, BatchResult)}) of the plan run with 1 and with 2 workers."""
    tmp = tmp_path_factory.mktemp("batch")
    plan = load_plan(_plan(tmp))
    runs = {}
    for w in (1, 2):
        out = tmp / f"out{w}"
        runs[w] = (out, run_batch(plan, out, workers=w, progress=False, job_fn=killing_job))
    return plan, runs


def _status(result) -> dict[str, str]:
    return {r["key"]: r["status"] for r in result.rows}


def test_rows_ok_error_and_crash_recorded(batches):
    """The sample's jobs finish; the empty folder's jobs are errors naming it; the killed worker's are 'crashed'."""
    _, runs = batches
    for out, result in runs.values():
        st = _status(result)
        assert st == {"default/sample": "ok", "default/empty": "error", f"default/{DOOMED}": "crashed",
                      "fewer/sample": "ok", "fewer/empty": "error", f"fewer/{DOOMED}": "crashed"}
        msg = {r["key"]: r["message"] for r in result.rows}
        assert "empty" in msg["default/empty"] and "--format" in msg["default/empty"]
        assert "died" in msg[f"fewer/{DOOMED}"]
        listed = json.loads((out / "jobs.json").read_text())["jobs"]
        assert [j["key"] for j in listed] == [j.key for j in batches[0].jobs]  # plan order, not completion order
        assert [j["status"] for j in listed] == [st[j["key"]] for j in listed]


def test_job_folder_is_what_vslam_run_writes(batches, tmp_path):
    """A job's folder holds the files `vslam run` writes for the same options, and the same trajectory."""
    out, _ = batches[1][2]
    from vslam.cli import main

    ref = tmp_path / "ref"
    assert main(["run", str(SAMPLE), "-o", str(ref), "--max-frames", str(FRAMES), "--no-progress"]) == 0
    job = out / "default" / "sample"
    assert sorted(p.name for p in job.iterdir()) == sorted(p.name for p in ref.iterdir())
    for name in ("trajectory.kitti.txt", "trajectory.tum", "keyframes.g2o"):
        assert (job / name).read_bytes() == (ref / name).read_bytes(), name
    assert json.loads((job / "summary.json").read_text())["frames"] == FRAMES


def test_same_trajectories_with_one_and_two_workers(batches):
    """Every finished job's trajectories are byte-identical whatever the worker count."""
    (o1, _), (o2, _) = batches[1][1], batches[1][2]
    for key in ("default/sample", "fewer/sample"):
        for name in ("trajectory.kitti.txt", "trajectory.tum"):
            assert (o1 / key / name).read_bytes() == (o2 / key / name).read_bytes(), f"{key}/{name}"
    # ... and the two configurations really differ (the comparison is not between equal runs).
    a = np.loadtxt(o1 / "default/sample/trajectory.kitti.txt")
    b = np.loadtxt(o1 / "fewer/sample/trajectory.kitti.txt")
    assert a.shape == b.shape == (FRAMES, 12) and not np.array_equal(a, b)


def test_leaderboard_of_the_batch(batches):
    """leaderboard.csv rows: each job in plan order with its status; APE equals the run's metrics.json."""
    from vslam.batch.leaderboard import collect_rows, write_leaderboard

    out, _ = batches[1][2]
    paths = write_leaderboard(out, collect_rows([out]))
    rows = list(csv.DictReader(open(paths["csv"])))
    assert [f"{r['config']}/{r['sequence']}" for r in rows] == [j.key for j in batches[0].jobs]
    m = json.loads((out / "default/sample/metrics.json").read_text())
    ok = rows[0]
    assert float(ok["ape_se3_m"]) == m["ape"]["rmse"] and ok["report"] == "default/sample/report.html"
    page = paths["html"].read_text()
    assert "data:image/png;base64," in page and 'href="default/sample/report.html"' in page and "<script>" in page
    assert "src=\"http" not in page  # self-contained


def test_resume_reruns_only_incomplete_jobs(batches, tmp_path):
    """--resume: complete jobs are skipped (files untouched), the one whose summary.json is gone runs again and
    gives the same trajectory (a plan of the sample's jobs only, into the batch's folder)."""
    full, runs = batches
    out, _ = runs[2]
    plan_file = tmp_path / "plan.yaml"
    plan_file.write_text(Path(full.path).read_text().replace("  - empty\n", "").replace(
        f"  - {{path: {SAMPLE}, name: {DOOMED}}}\n", ""))
    plan = load_plan(plan_file)
    assert [j.key for j in plan.jobs] == ["default/sample", "fewer/sample"]
    kept = out / "default/sample/trajectory.kitti.txt"
    stamp = kept.stat().st_mtime_ns
    before = (out / "fewer/sample/trajectory.kitti.txt").read_bytes()
    (out / "fewer/sample/summary.json").unlink()
    with pytest.raises(VslamError, match="--resume"):
        run_batch(plan, out, workers=1, progress=False, job_fn=killing_job)
    result = run_batch(plan, out, workers=1, resume=True, progress=False, job_fn=killing_job)
    assert result.skipped == ["default/sample"]
    assert _status(result) == {"default/sample": "ok", "fewer/sample": "ok"}
    assert "complete already" in result.rows[0]["message"] and "complete" not in result.rows[1]["message"]
    assert kept.stat().st_mtime_ns == stamp
    assert (out / "fewer/sample/trajectory.kitti.txt").read_bytes() == before
    assert json.loads((out / "fewer/sample/summary.json").read_text())["frames"] == FRAMES


def test_timeout_stops_the_run_and_is_reported(tmp_path):
    """A job past its time-out stops at the next frame, writes its outputs (summary.json: interrupted) and is
    reported 'timeout'."""
    plan = tmp_path / "plan.yaml"
    plan.write_text(f"sequences: [{SAMPLE}]\nconfigs: {{default: {{}}}}\ntimeout: 0.000001\n")
    job = load_plan(plan).jobs[0]
    row = run_job(job, str(tmp_path / "out"))
    assert row["status"] == "timeout" and "time-out" in row["message"]
    s = json.loads((tmp_path / "out/default/sample/summary.json").read_text())
    assert s["interrupted"] is True and s["frames"] < 200


def test_plan_sweeps_and_errors(tmp_path):
    """Lists in overrides sweep (one configuration per value, named by it); bad settings name the plan."""
    plan = tmp_path / "plan.yaml"
    plan.write_text(f"sequences: [{SAMPLE}]\n"
                    "configs: {s: {overrides: {frontend.features.n_features: [500, 1000], run.loop_closure: false}}}\n"
                    "overrides: {run.max_frames: 5}\n")
    p = load_plan(plan)
    assert [c.name for c in p.configs] == ["s-n_features=500", "s-n_features=1000"]
    assert p.configs[1].overrides == {"run": {"max_frames": 5, "loop_closure": False},
                                      "frontend": {"features": {"n_features": 1000}}}
    plan.write_text(f"sequences: [{SAMPLE}]\nconfigs: {{x: {{overrides: {{frontend.features.n_feat: 5}}}}}}\n")
    with pytest.raises(VslamError, match=r"plan\.yaml: configuration 'x'.*n_feat"):
        load_plan(plan)
    plan.write_text(f"sequences: [{tmp_path}/nothing*]\nconfigs: {{x: {{}}}}\n")
    with pytest.raises(VslamError, match="no folder matches"):
        load_plan(plan)


def test_missing_dask_says_how_to_install(monkeypatch):
    """Without dask[distributed] the command says which extra to install."""
    from vslam.batch import engine

    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(VslamError, match=r"pip install 'vslam\[batch\]'"):
        engine.import_distributed()


def _evo_ape(gt_file: Path, est_file: Path, n: int) -> float:
    """evo's APE translation RMSE (SE(3) Umeyama) of the first n poses of two KITTI pose files."""
    from evo.core import metrics, sync  # noqa: F401
    from evo.core.trajectory import PosePath3D
    from evo.tools import file_interface

    gt = file_interface.read_kitti_poses_file(str(gt_file))
    est = file_interface.read_kitti_poses_file(str(est_file))
    gt = PosePath3D(poses_se3=gt.poses_se3[:n])
    est = PosePath3D(poses_se3=est.poses_se3[:n])
    est.align(gt, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def test_leaderboard_from_run_folders(batches, tmp_path):
    """`vslam leaderboard DIR` over a folder of run folders: one row each, APE as evo computes it."""
    from vslam.cli import main

    out, _ = batches[1][1]
    assert main(["leaderboard", str(out / "fewer"), "-o", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "leaderboard.csv")))
    assert [(x["config"], x["sequence"], x["status"]) for x in rows] == [("fewer", "sample", "ok")]
    ape = _evo_ape(SAMPLE / "poses" / "00.txt", out / "fewer/sample/trajectory.kitti.txt", FRAMES)
    assert float(rows[0]["ape_se3_m"]) == pytest.approx(ape, rel=1e-9, abs=1e-12)
    assert int(rows[0]["loops"]) == 0 and int(rows[0]["frames"]) == FRAMES


def test_peer_rows_match_the_reference_numbers(tmp_path):
    """The stored peers' trajectories of S2, evaluated as leaderboard rows: APE SE(3) and Sim(3) as evo measured
    them (../shared/data/README.md: LIBVISO2 1.118 / 0.246 m, ORB-SLAM3 0.897 / 0.067 m)."""
    from vslam.batch.leaderboard import collect_rows, evaluate_peers

    s2 = data_path("kitti_odometry", "sequences", "S2")
    peers = data_path("peers")
    jobs = [{"sequence": "S2", "sequence_path": str(s2), "gt": None, "format": None, "config": "x",
             "peers": {"LIBVISO2": str(peers / "libviso2_kitti_S2.kitti.txt"),
                       "ORB-SLAM3": str(peers / "orbslam3_kitti_S2.kitti.txt")}}]
    info = evaluate_peers(tmp_path, jobs)
    assert [i["status"] for i in info] == ["ok", "ok"]
    rows = {r["config"]: r for r in collect_rows([tmp_path]) if r["kind"] == "peer"}
    assert rows["LIBVISO2"]["ape_se3_m"] == pytest.approx(1.118, abs=6e-4)
    assert rows["LIBVISO2"]["ape_sim3_m"] == pytest.approx(0.246, abs=6e-4)
    assert rows["ORB-SLAM3"]["ape_se3_m"] == pytest.approx(0.897, abs=6e-4)
    assert rows["ORB-SLAM3"]["ape_sim3_m"] == pytest.approx(0.067, abs=6e-4)
    assert rows["LIBVISO2"]["frames"] == 51 and (tmp_path / "peers/LIBVISO2/S2/report.html").is_file()


def test_watchdog_ends_a_hung_worker_and_marks_the_timeout(tmp_path):
    """A run stuck inside a frame past its time-out and grace: the watchdog writes the job's time-out mark and
    ends the process (here a stand-in for a worker), which the engine then reports as the job's time-out."""
    import subprocess

    from vslam.batch.engine import _lost_worker_row
    from vslam.batch.job import state_dir

    plan = tmp_path / "plan.yaml"
    plan.write_text(f"sequences: [{SAMPLE}]\nconfigs: {{default: {{}}}}\ntimeout: 1\n")
    state_dir(tmp_path / "out").mkdir(parents=True)
    code = ("import time, sys; from vslam.batch.plan import load_plan; from vslam.batch.job import _watchdog; "
            f"job = load_plan({str(plan)!r}).jobs[0]; _watchdog(job, __import__('pathlib').Path({str(tmp_path / 'out')!r}), "
            "time.perf_counter() + 0.2); time.sleep(30); sys.exit(0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=25)
    assert r.returncode == 70
    job = load_plan(plan).jobs[0]
    row = _lost_worker_row(job, tmp_path / "out", RuntimeError("worker died"))
    assert row["status"] == "timeout" and "grace" in row["message"]
    (state_dir(tmp_path / "out") / "timeout-default__sample.txt").unlink()
    assert _lost_worker_row(job, tmp_path / "out", RuntimeError("worker died"))["status"] == "crashed"
