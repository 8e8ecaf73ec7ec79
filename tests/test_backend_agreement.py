"""Our Gauss-Newton reaches GTSAM's optimum on the standard benchmarks; the cost is evaluated by GTSAM itself."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from conftest import data_path
from vslam.backend.g2o_io import read_g2o
from vslam.backend.gauss_newton import optimize
from vslam.backend.gtsam_backend import optimize_gtsam

# GTSAM 4.3.0 Gauss-Newton optima from ../shared/data/README.md (first pose fixed by a prior).
REFERENCE = {
    "sphere2500": (3, 675.7009629),
    "parking-garage": (3, 0.634192),
    "smallGrid3D": (3, 517.925335),
    "intel": (2, 22.502117),
    "M3500": (2, 68.9574),
}


def gtsam_cost_of(path, is3d: bool, node_ids: list[int], poses: np.ndarray) -> float:
    """GTSAM's graph.error of our poses on GTSAM's own graph (readG2o + prior on the first pose)."""
    g, v = gtsam.readG2o(str(path), is3d)
    if is3d:
        g.add(gtsam.PriorFactorPose3(0, v.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    else:
        g.add(gtsam.PriorFactorPose2(0, v.atPose2(0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    values = gtsam.Values()
    for nid, T in zip(node_ids, poses):
        if is3d:
            values.insert(nid, gtsam.Pose3(T))
        else:
            values.insert(nid, gtsam.Pose2(T[0, 2], T[1, 2], np.arctan2(T[1, 0], T[0, 0])))
    return g.error(values)


@pytest.mark.parametrize("name", list(REFERENCE))
def test_gauss_newton_reaches_gtsam_optimum(name: str) -> None:
    dim, reference = REFERENCE[name]
    path = data_path("posegraphs", f"{name}.g2o")
    graph = read_g2o(path)
    graph.fix(graph.node_ids[0])
    result = optimize(graph, solver="gn")
    assert result.converged
    cost = gtsam_cost_of(path, dim == 3, result.node_ids, result.poses)
    assert cost == pytest.approx(reference, rel=1e-6)
    assert result.final_cost == pytest.approx(cost, rel=1e-9)  # our cost function is GTSAM's
    assert len(result.log) == result.iterations and result.log[-1].cost == result.final_cost


def test_levenberg_marquardt_and_gtsam_backend_agree_on_smallgrid() -> None:
    path = data_path("posegraphs", "smallGrid3D.g2o")
    graph = read_g2o(path)
    graph.fix(graph.node_ids[0])
    ours = optimize(graph, solver="lm")
    theirs = optimize_gtsam(graph, solver="gn")
    assert ours.final_cost == pytest.approx(517.925335, rel=1e-6)
    assert theirs.final_cost == pytest.approx(517.925335, rel=1e-6)
    # Both stop at a relative decrease of 1e-5; the cost surface is flat there, so poses agree to ~1e-4.
    np.testing.assert_allclose(ours.poses, theirs.poses, atol=1e-3)


def test_bad_step_falls_back_to_damping() -> None:
    # From poses scrambled far from the optimum plain GN steps overshoot; the LM fallback must never raise the cost.
    path = data_path("posegraphs", "intel.g2o")
    graph = read_g2o(path)
    graph.fix(graph.node_ids[0])
    rng = np.random.default_rng(0)
    poses = graph.poses.copy()
    poses[1:, :2, 2] += rng.normal(scale=5.0, size=(len(poses) - 1, 2))
    result = optimize(graph.with_poses(poses), solver="gn", max_iterations=30)
    costs = [result.initial_cost] + [it.cost for it in result.log]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    assert result.final_cost < result.initial_cost


@pytest.mark.parametrize("kernel", ["huber", "cauchy", "tukey", "gm", "dcs"])
def test_robust_costs_equal_gtsam_robust_noise_models(kernel: str) -> None:
    from vslam.backend.gauss_newton import graph_cost
    from vslam.backend.gtsam_backend import build_factor_graph, pose_values
    from vslam.backend.kernels import make_kernel

    graph = read_g2o(data_path("posegraphs", "intel.g2o"))
    graph.fix(graph.node_ids[0])
    spec = {"odometry": None, "loop": make_kernel(kernel, 0.7)}
    theirs = build_factor_graph(graph, spec).error(pose_values(graph))
    assert graph_cost(graph, spec) == pytest.approx(theirs, rel=1e-10)


def test_cauchy_on_loops_reaches_the_same_optimum_as_gtsam_lm() -> None:
    from vslam.backend.kernels import Cauchy

    graph = read_g2o(data_path("posegraphs", "intel.g2o"))
    graph.fix(graph.node_ids[0])
    spec = {"odometry": None, "loop": Cauchy(1.0)}
    ours = optimize(graph, solver="gn", kernel=spec, relative_tolerance=1e-9)
    theirs = optimize_gtsam(graph, solver="lm", kernel=spec, relative_tolerance=1e-9)
    assert ours.final_cost == pytest.approx(theirs.final_cost, rel=1e-7)
