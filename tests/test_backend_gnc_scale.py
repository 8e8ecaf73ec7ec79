"""GNC on a generated Manhattan world with 5 % random false loops: the clean optimum back (RMSE against it), every
false loop rejected and named by `vslam optimize --gnc --report --json`, the cost split by edge kind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import data_path
from vslam.backend.g2o_io import read_g2o, write_g2o
from vslam.backend.gauss_newton import graph_cost, optimize
from vslam.backend.gnc import gnc_optimize, inlier_threshold
from vslam.backend.graph import PoseGraph
from vslam.backend.synthetic_graphs import manhattan_world, with_false_loops
from vslam.cli import main

NUM_POSES, NUM_FALSE = 3000, 150  # 5 %; scripts/bench_backend.py runs the 10k-pose, 500-loop case


def position_rmse(poses: np.ndarray, reference: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((poses[:, :2, 2] - reference[:, :2, 2]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def world() -> tuple[PoseGraph, np.ndarray, PoseGraph]:
    """(clean graph, its least-squares optimum, the graph with the false loops appended last)."""
    clean = manhattan_world(NUM_POSES, seed=1, size=18)
    optimum = optimize(clean)
    assert optimum.converged
    return clean, optimum.poses, with_false_loops(clean, NUM_FALSE, seed=2)


def test_family_wise_bound_is_the_chi_square_quantile_at_p_to_the_one_over_m() -> None:
    from scipy.stats import chi2

    assert inlier_threshold(0.95, 3) == pytest.approx(chi2.ppf(0.95, 3), rel=1e-12)
    assert inlier_threshold(0.95, 6, 1000) == pytest.approx(chi2.ppf(0.95 ** (1 / 1000), 6), rel=1e-9)


def test_gnc_alone_rejects_true_loops_at_this_scale(world) -> None:
    # The failure the re-admission fixes: TLS's verdict at the per-edge threshold drops dozens of true loops.
    clean, optimum, corrupted = world
    result = gnc_optimize(corrupted, probability=0.95, readmit=False)
    is_false = np.arange(corrupted.num_edges) >= clean.num_edges
    assert not result.inliers[is_false].any()
    assert np.count_nonzero(~result.inliers[~is_false]) > 20
    assert position_rmse(result.poses, optimum) > 0.01


def test_cli_gnc_recovers_the_clean_optimum_and_reports_the_false_loops(world, tmp_path: Path, capsys) -> None:
    clean, optimum, corrupted = world
    src, dst = tmp_path / "manhattan_false.g2o", tmp_path / "out.g2o"
    write_g2o(src, corrupted)
    code = main(["optimize", str(src), "--gnc", "--report", "--json", "-o", str(dst)])
    out = capsys.readouterr().out
    assert code == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert position_rmse(read_g2o(dst).poses, optimum) <= 0.01
    report = summary["report"]
    assert report["rejected_by"] == "gnc"
    rejected = sorted(e["edge"] for e in report["edges_rejected"])
    assert rejected == list(range(clean.num_edges, corrupted.num_edges))  # exactly the false loops
    assert report["cost_odometry"] + report["cost_loop"] == pytest.approx(summary["final_cost"], rel=1e-9)
    # The split's oracle: the cost of the clean graph's odometry and loop edges at the written poses.
    written = read_g2o(dst)
    odometry_only = PoseGraph(2)
    odometry_only.add_nodes(np.asarray(written.node_ids), written.poses)
    e = clean.edges()
    odometry_only.add_edges(e.i[~e.is_loop], e.j[~e.is_loop], e.measurements[~e.is_loop],
                            e.information[~e.is_loop])
    assert report["cost_odometry"] == pytest.approx(graph_cost(odometry_only), rel=1e-9)
    assert f"edges rejected by gnc: {NUM_FALSE}" in out


def test_report_names_kernel_rejections_and_splits_the_robust_cost(capsys) -> None:
    src = data_path("posegraphs", "intel.g2o")
    code = main(["optimize", str(src), "--kernel", "cauchy", "--json", "--report"])
    out = capsys.readouterr().out
    assert code == 0
    summary = json.loads(out.strip().splitlines()[-1])
    report = summary["report"]
    assert report["rejected_by"] == "kernel" and report["edges_repaired"] == []
    assert report["cost_odometry"] + report["cost_loop"] == pytest.approx(summary["final_cost"], rel=1e-9)
