"""Evaluator agreement tests: reference numbers (evo's result files, the KITTI devkit), evo's Python API, geometry."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from conftest import data_path
from vslam.errors import VslamError
from vslam.evaluation import align_trajectory, compute_evaluation, evaluate, umeyama, write_results
from vslam.evaluation.kitti_metric import kitti_metric
from vslam.evaluation.metrics import pairs_by_path, rpe_pairs
from vslam.geometry.se3 import make_pose, se3_exp
from vslam.geometry.so3 import so3_exp
from vslam.trajectory import Trajectory, read_trajectory, read_tum, write_tum

REL = 1e-6

# ../shared/data/README.md, from evo's result files (test/data/res_files) and the KITTI devkit.
README_APE = {
    "KITTI_00_ORB.txt": (1.3034497145650266, 1.1569971285389768, 1.065624769555848, 3.587949120678954),
    "KITTI_00_SPTAM.txt": (3.738487907582613, 3.4909766330848684, 3.6425846417432637, 7.7689774065713175),
}
README_RPE_10M = {
    "KITTI_00_ORB.txt": (0.22626134329310163, 0.16901737200653275),
    "KITTI_00_SPTAM.txt": (0.27607109043606004, 0.22284797909537604),
}


@pytest.fixture(scope="module")
def kitti00():
    """Ground truth and the two peer estimates of KITTI 00 as Trajectory objects."""
    folder = data_path("trajectories")
    return {
        name: read_trajectory(folder / name, "kitti")
        for name in ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt")
    }


def _evo():
    """evo's modules, skipping the test when evo is not installed."""
    pytest.importorskip("evo")
    from evo.core import metrics, sync, trajectory
    from evo.core.units import Unit

    return metrics, trajectory, sync, Unit


def _evo_path(traj: Trajectory):
    """An evo PosePath3D of the same poses."""
    _, trajectory, _, _ = _evo()
    return trajectory.PosePath3D(poses_se3=[p.copy() for p in traj.poses])


def _evo_stats(metric, data) -> dict:
    metric.process_data(data)
    return metric.get_all_statistics()


def _assert_stats(ours: dict, ref: dict, rel: float = REL) -> None:
    for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        assert ours[key] == pytest.approx(float(ref[key]), rel=rel, abs=1e-12), key


# ---------------------------------------------------------------- reference numbers (README)


@pytest.mark.parametrize("name", ["KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt"])
def test_ape_se3_matches_evo_result_files(kitti00, name):
    m = evaluate(kitti00["KITTI_00_gt.txt"], kitti00[name], align="se3", kitti=False)
    rmse, mean, median, mx = README_APE[name]
    assert m["ape"]["rmse"] == pytest.approx(rmse, rel=REL)
    assert m["ape"]["mean"] == pytest.approx(mean, rel=REL)
    assert m["ape"]["median"] == pytest.approx(median, rel=REL)
    assert m["ape"]["max"] == pytest.approx(mx, rel=REL)


@pytest.mark.parametrize("name", ["KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt"])
def test_rpe_10m_matches_evo_result_files(kitti00, name):
    # evo's result files were made by a release whose metre pairs did not start at pose 0.
    m = evaluate(
        kitti00["KITTI_00_gt.txt"], kitti00[name], delta=10, delta_unit="m", kitti=False, legacy_path_pairs=True
    )
    rmse, mean = README_RPE_10M[name]
    assert m["rpe"]["translation"]["rmse"] == pytest.approx(rmse, rel=REL)
    assert m["rpe"]["translation"]["mean"] == pytest.approx(mean, rel=REL)


def test_kitti_metric_matches_devkit(kitti00):
    m = evaluate(kitti00["KITTI_00_gt.txt"], kitti00["KITTI_00_ORB.txt"], kitti=True)
    k = m["kitti"]
    assert k["t_err_percent"] == pytest.approx(0.6997, abs=1e-4)
    assert k["r_err_deg_per_100m"] == pytest.approx(0.2533, abs=1e-4)
    # The devkit's own stats.txt, printed with %f: 0.006997 0.000044.
    assert f"{k['t_err']:f} {k['r_err_rad_per_m']:f}" == "0.006997 0.000044"
    assert set(k["per_length"]) == {"100", "200", "300", "400", "500", "600", "700", "800"}
    n = sum(v["n_segments"] for v in k["per_length"].values())
    assert n == k["n_segments"]
    # The overall mean is the segment-weighted mean of the per-length means.
    weighted = sum(v["t_err_percent"] * v["n_segments"] for v in k["per_length"].values()) / n
    assert weighted == pytest.approx(k["t_err_percent"], rel=1e-5)


@pytest.mark.parametrize(
    "name,t_err,r_err",
    [("KITTI_00_ORB.txt", 0.0069973371, 4.421829e-05), ("KITTI_00_SPTAM.txt", 0.0148696555, 9.73420028e-05)],
)
def test_kitti_metric_matches_compiled_devkit_code(kitti00, name, t_err, r_err):
    # Means printed with %.9g by the devkit's calcSequenceErrors + saveStats (C float types kept), re-typed in C++
    # and compiled with g++ -O2 for this check: the per-segment errors agreed bit for bit.
    summary, _ = kitti_metric(kitti00["KITTI_00_gt.txt"].poses, kitti00[name].poses)
    assert summary["t_err"] == pytest.approx(t_err, rel=1e-7)
    assert summary["r_err_rad_per_m"] == pytest.approx(r_err, rel=1e-6)


def test_kitti_metric_segments_follow_devkit_rules(kitti00):
    gt = kitti00["KITTI_00_gt.txt"]
    _, seg = kitti_metric(gt.poses, kitti00["KITTI_00_ORB.txt"].poses)
    assert np.all(seg.first_frame % 10 == 0)
    path = gt.path_lengths()
    # Each segment ends at the first frame whose path from the start exceeds the length; the devkit sums the path
    # in float32, which drifts by a few mm over the 3.7 km (hence the tolerance).
    span = path[seg.last_frame] - path[seg.first_frame]
    before = path[seg.last_frame - 1] - path[seg.first_frame]
    assert np.all(span > seg.length - 1e-2)
    assert np.all(before <= seg.length + 1e-2)


def test_kitti_metric_of_perfect_estimate_is_zero(kitti00):
    gt = kitti00["KITTI_00_gt.txt"]
    summary, _ = kitti_metric(gt.poses, gt.poses)
    assert summary["t_err_percent"] < 1e-4
    # float32 trace rounding leaves at most acos(1 - 6e-8) ~ 3.5e-4 rad per segment, / 100 m.
    assert summary["r_err_rad_per_m"] < 4e-6


def test_kitti_metric_unequal_counts_is_a_clear_error(kitti00):
    gt = kitti00["KITTI_00_gt.txt"]
    with pytest.raises(VslamError, match="4541 ground-truth poses but 4540"):
        kitti_metric(gt.poses, gt.poses[:-1])
    with pytest.raises(VslamError, match="cannot associate by index"):
        evaluate(gt, gt.subset(np.arange(4540)), association="index")


def test_kitti_metric_too_short_ground_truth_is_a_clear_error(kitti00):
    gt = kitti00["KITTI_00_gt.txt"].subset(np.arange(50))
    with pytest.raises(VslamError, match="KITTI metric needs more than 100 m"):
        evaluate(gt, gt, kitti=True)
    assert "kitti" not in evaluate(gt, gt)  # automatic: omitted on short paths


PEER_APE = [  # README "Peers on the real clips": evo_ape kitti GT EST -a [-s], translation RMSE to 3 decimals
    ("kitti_raw/ground_truth/2011_09_26_drive_0001_sync.txt", "libviso2_kitti_raw_0001.kitti.txt", "se3", 0.281),
    ("kitti_raw/ground_truth/2011_09_26_drive_0001_sync.txt", "orbslam3_kitti_raw_0001.kitti.txt", "se3", 0.049),
    ("kitti_odometry/poses/S2.txt", "libviso2_kitti_S2.kitti.txt", "se3", 1.118),
    ("kitti_odometry/poses/S2.txt", "orbslam3_kitti_S2.kitti.txt", "se3", 0.897),
    ("kitti_odometry/poses/S2.txt", "libviso2_kitti_S2.kitti.txt", "sim3", 0.246),
    ("kitti_odometry/poses/S2.txt", "orbslam3_kitti_S2.kitti.txt", "sim3", 0.067),
]


@pytest.mark.parametrize("gt_rel,est_name,align,rmse", PEER_APE)
def test_ape_of_peers_on_real_clips_matches_readme(gt_rel, est_name, align, rmse):
    gt = read_trajectory(data_path(*gt_rel.split("/")), "kitti")
    est = read_trajectory(data_path("peers", est_name), "kitti")
    assert evaluate(gt, est, align=align)["ape"]["rmse"] == pytest.approx(rmse, abs=5e-4)


# ---------------------------------------------------------------- against evo's Python API


@pytest.mark.parametrize("align", ["sim3", "se3", "origin", "none"])
def test_ape_translation_and_rotation_match_evo(kitti00, align):
    metrics, _, _, _ = _evo()
    gt, est = kitti00["KITTI_00_gt.txt"], kitti00["KITTI_00_SPTAM.txt"]
    ours = evaluate(gt, est, align=align, kitti=False)
    ref_path, est_path = _evo_path(gt), _evo_path(est)
    if align == "origin":
        est_path.align_origin(ref_path)
    elif align != "none":
        est_path.align(ref_path, correct_scale=(align == "sim3"))
    _assert_stats(ours["ape"], _evo_stats(metrics.APE(metrics.PoseRelation.translation_part), (ref_path, est_path)))
    ref_rot = _evo_stats(metrics.APE(metrics.PoseRelation.rotation_angle_deg), (ref_path, est_path))
    _assert_stats(ours["ape_rotation_deg"], ref_rot)


@pytest.mark.parametrize(
    "delta,unit,all_pairs,from_ref",
    [(10, "m", False, False), (10, "m", True, False), (1, "frames", False, False), (5, "frames", True, False),
     (50, "m", False, True), (3, "m", True, True)],
)
def test_rpe_matches_evo(kitti00, delta, unit, all_pairs, from_ref):
    metrics, _, _, Unit = _evo()
    gt, est = kitti00["KITTI_00_gt.txt"], kitti00["KITTI_00_ORB.txt"]
    ours = evaluate(
        gt, est, delta=delta, delta_unit=unit, all_pairs=all_pairs, kitti=False,
        pairs_from="reference" if from_ref else "estimate",
    )
    evo_unit = Unit.meters if unit == "m" else Unit.frames
    for relation, key in ((metrics.PoseRelation.translation_part, "translation"),
                          (metrics.PoseRelation.rotation_angle_deg, "rotation_deg")):
        rpe = metrics.RPE(relation, delta, evo_unit, 0.1, all_pairs, from_ref)
        ref = _evo_stats(rpe, (_evo_path(gt), _evo_path(est)))
        assert ours["rpe"]["n_pairs"] == len(rpe.error)
        _assert_stats(ours["rpe"][key], ref)


def test_rpe_sim3_scale_correction_matches_evo(kitti00):
    metrics, _, _, Unit = _evo()
    gt, est = kitti00["KITTI_00_gt.txt"], kitti00["KITTI_00_SPTAM.txt"]
    half = est.transformed(np.eye(4), scale=0.5)  # a monocular-like estimate at the wrong scale
    ours = evaluate(gt, half, align="sim3", delta=10, delta_unit="m", kitti=False)
    ref_path, est_path = _evo_path(gt), _evo_path(half)
    est_path.align(ref_path, correct_scale=True)  # evo_rpe -as
    ref = _evo_stats(metrics.RPE(metrics.PoseRelation.translation_part, 10, Unit.meters), (ref_path, est_path))
    _assert_stats(ours["rpe"]["translation"], ref)
    assert ours["alignment"]["scale"] == pytest.approx(2.0, rel=0.05)


def _evo_filter_path(poses, delta, all_pairs):
    from evo.core import filters

    return np.array(filters.filter_pairs_by_path(list(poses), delta, 0.1 * delta, all_pairs), dtype=int)


@pytest.mark.parametrize("all_pairs", [False, True])
def test_path_pairs_equal_evo_with_stops_and_exact_steps(all_pairs):
    _evo()
    rng = np.random.default_rng(7)
    steps = rng.choice([0.0, 0.25, 0.5, 1.0, 1.25], size=400)  # stationary runs and exactly representable steps
    steps[100:140] = 0.0
    x = np.concatenate([[0.0], np.cumsum(steps)])
    poses = make_pose(np.eye(3), np.column_stack([x, np.zeros_like(x), np.zeros_like(x)]))
    for delta in (0.5, 2.0, 5.0, 7.75):
        ours = pairs_by_path(poses[:, :3, 3], delta, all_pairs=all_pairs)
        assert np.array_equal(ours, _evo_filter_path(poses, delta, all_pairs).reshape(-1, 2)), delta


@pytest.mark.parametrize("sparse", ["estimate", "ground_truth"])
def test_tum_files_needing_association_match_evo(kitti00, tmp_path, sparse):
    metrics, trajectory, sync, Unit = _evo()
    from evo.tools import file_interface

    times = np.loadtxt(data_path("trajectories", "KITTI_00_gt_times.txt"))
    rng = np.random.default_rng(3)
    keep = np.sort(rng.choice(len(times), size=3000, replace=False))  # one side misses a third of the frames
    full = np.arange(len(times))
    gt_ids, est_ids = (full, keep) if sparse == "estimate" else (keep, full)
    jitter = rng.uniform(-0.004, 0.004, size=len(est_ids))  # within --max-time-diff 0.01 s: clocks differ
    gt = Trajectory(times[gt_ids], kitti00["KITTI_00_gt.txt"].poses[gt_ids])
    est = Trajectory(times[est_ids] + jitter, kitti00["KITTI_00_ORB.txt"].poses[est_ids])
    gt_file, est_file = tmp_path / "gt.tum", tmp_path / "est.tum"
    write_tum(gt_file, gt)
    write_tum(est_file, est)

    ours = evaluate(read_tum(gt_file), read_tum(est_file), align="sim3", delta=10, delta_unit="m", kitti=False)
    assert ours["association"]["method"] == "timestamps"
    assert ours["association"]["n_matched"] == 3000

    ref_t = file_interface.read_tum_trajectory_file(str(gt_file))
    est_t = file_interface.read_tum_trajectory_file(str(est_file))
    ref_t, est_t = sync.associate_trajectories(ref_t, est_t, max_diff=0.01)
    rpe = _evo_stats(metrics.RPE(metrics.PoseRelation.translation_part, 10, Unit.meters), (ref_t, est_t))
    est_aligned = copy.deepcopy(est_t)
    est_aligned.align(ref_t, correct_scale=True)
    ape = _evo_stats(metrics.APE(metrics.PoseRelation.translation_part), (ref_t, est_aligned))
    _assert_stats(ours["ape"], ape)
    # Under sim3 our RPE uses the scale-corrected estimate (evo_rpe -as); evo_rpe without -a compares with se3.
    ours_se3 = evaluate(read_tum(gt_file), read_tum(est_file), align="se3", delta=10, delta_unit="m", kitti=False)
    _assert_stats(ours_se3["rpe"]["translation"], rpe)


# ---------------------------------------------------------------- closed-form geometry


def _synthetic(n: int = 300, seed: int = 0) -> Trajectory:
    """A smooth random 3-D trajectory of n poses (about 1 m steps)."""
    rng = np.random.default_rng(seed)
    xi = np.cumsum(rng.normal(0, [0.02, 0.02, 0.02, 0.3, 0.3, 1.0], size=(n, 6)) * 0.2, axis=0)
    return Trajectory(np.arange(n) * 0.1, se3_exp(xi))


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    T = se3_exp(np.array([0.3, -0.2, 1.1, 4.0, -2.0, 0.5]))
    dst = 2.5 * src @ T[:3, :3].T + T[:3, 3]
    R, t, s = umeyama(src, dst, with_scale=True)
    assert np.allclose(R, T[:3, :3], atol=1e-12) and np.allclose(t, T[:3, 3], atol=1e-12)
    assert s == pytest.approx(2.5, rel=1e-12)


def test_alignment_removes_rigid_and_similarity_transforms():
    gt = _synthetic()
    T = se3_exp(np.array([0.1, 0.5, -0.3, 10.0, -3.0, 2.0]))
    moved = gt.transformed(T, scale=0.3)
    m = evaluate(gt, moved, align="sim3", kitti=False)
    assert m["ape"]["max"] < 1e-9 and m["ape_rotation_deg"]["max"] < 1e-6
    assert m["rpe"]["translation"]["max"] < 1e-9
    assert m["alignment"]["scale"] == pytest.approx(1 / 0.3, rel=1e-10)
    rigid = evaluate(gt, gt.transformed(T), align="se3", kitti=False)
    assert rigid["ape"]["max"] < 1e-9
    origin = evaluate(gt, gt.transformed(T), align="origin", kitti=False)
    assert origin["ape"]["max"] < 1e-9
    none = evaluate(gt, gt.transformed(T), align="none", kitti=False)
    assert none["ape"]["min"] > 1.0  # unaligned, the offset shows
    assert none["rpe"]["translation"]["max"] < 1e-9  # RPE does not care


def test_rpe_of_a_known_constant_drift():
    gt = _synthetic(200, seed=2)
    # Each relative motion picks up the same small body-frame error D: RPE over 1 frame is exactly |D|.
    D = make_pose(so3_exp(np.array([0.0, 0.0, 0.01])), np.array([0.03, 0.04, 0.0]))
    rel = np.linalg.inv(gt.poses[:-1]) @ gt.poses[1:]
    est = [gt.poses[0]]
    for r in rel:
        est.append(est[-1] @ r @ D)
    est = Trajectory(gt.timestamps, np.array(est))
    m = evaluate(gt, est, align="none", kitti=False)
    assert m["rpe"]["translation"]["rmse"] == pytest.approx(0.05, rel=1e-9)
    assert m["rpe"]["rotation_deg"]["rmse"] == pytest.approx(np.rad2deg(0.01), rel=1e-9)
    assert m["rpe"]["n_pairs"] == 199


def test_rpe_pairs_by_index():
    poses = _synthetic(11).poses
    assert rpe_pairs(poses, 5, "frames").tolist() == [[0, 5], [5, 10]]
    assert rpe_pairs(poses, 5, "frames", all_pairs=True).tolist() == [[i, i + 5] for i in range(6)]
    with pytest.raises(VslamError, match="no pose pairs"):
        rpe_pairs(poses, 20, "frames")


def test_align_rejects_degenerate_estimates():
    gt = _synthetic(10)
    still = Trajectory(gt.timestamps, np.repeat(np.eye(4)[None], 10, axis=0))
    with pytest.raises(VslamError, match="degenerate"):
        align_trajectory(gt, still, "se3")


def test_timestamp_association_without_overlap_is_a_clear_error():
    gt = _synthetic(20)
    late = Trajectory(gt.timestamps + 100.0, gt.poses)
    with pytest.raises(VslamError, match="max-time-diff"):
        evaluate(gt, late)


# ---------------------------------------------------------------- outputs


def test_write_results_writes_metrics_and_self_contained_reports(kitti00, tmp_path):
    gt, est = kitti00["KITTI_00_gt.txt"], kitti00["KITTI_00_ORB.txt"]
    m = evaluate(gt, est, delta=10, delta_unit="m")
    paths = write_results(tmp_path / "out", gt, est, m)
    loaded = json.loads((tmp_path / "out" / "metrics.json").read_text())
    stats = {"rmse", "mean", "median", "std", "min", "max", "sse"}
    assert stats <= set(loaded["ape"]) and stats <= set(loaded["rpe"]["translation"])
    assert stats <= set(loaded["rpe"]["rotation_deg"])
    assert {"t_err_percent", "r_err_deg_per_100m", "per_length"} <= set(loaded["kitti"])
    assert loaded["ape"]["rmse"] == pytest.approx(m["ape"]["rmse"], rel=1e-15)
    for name in ("top_view", "ape_over_time", "rpe_histogram", "kitti_errors"):
        assert paths[name].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({name}.png)" in paths["report_md"].read_text()
    page = paths["report_html"].read_text()
    assert page.count('src="data:image/png;base64,') == 4
    assert 'src="http' not in page and ".png\"" not in page  # nothing outside the file


def test_compute_evaluation_exposes_per_pose_errors(kitti00):
    gt, est = kitti00["KITTI_00_gt.txt"], kitti00["KITTI_00_ORB.txt"]
    ev = compute_evaluation(gt, est, kitti=False)
    assert ev.ape.shape == (4541,) and ev.rpe_trans.shape == (4540,)
    assert np.sqrt(np.mean(ev.ape**2)) == pytest.approx(README_APE["KITTI_00_ORB.txt"][0], rel=REL)
