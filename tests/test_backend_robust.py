"""Robust kernels and GNC on M3500 with seeded false loop closures; RMSE against the clean optimum."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from vslam.backend.g2o_io import read_g2o
from vslam.backend.gauss_newton import optimize
from vslam.backend.gnc import gnc_optimize, tls_weights
from vslam.backend.graph import PoseGraph
from vslam.backend.kernels import KERNELS, make_kernel
from vslam.geometry.se2 import make_pose2


@pytest.fixture(scope="module")
def m3500() -> tuple[PoseGraph, np.ndarray]:
    graph = read_g2o(data_path("posegraphs", "M3500.g2o"))
    graph.fix(graph.node_ids[0])
    clean = optimize(graph)
    assert clean.final_cost == pytest.approx(68.9574, rel=1e-6)
    return graph, clean.poses


def with_false_loops(graph: PoseGraph, n: int, seed: int) -> PoseGraph:
    """Graph plus n false loop closures: uniform random node pairs, random relative poses (±10 m, ±pi),
    the information of the first EDGE_SE2."""
    rng = np.random.default_rng(seed)
    ids = np.asarray(graph.node_ids)
    a = rng.integers(0, len(ids), n)
    b = (a + rng.integers(2, len(ids) - 1, n)) % len(ids)  # never the same node, never an odometry pair
    Z = make_pose2(rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(-np.pi, np.pi, n))
    out = graph.copy()
    out.add_edges(ids[a], ids[b], Z, np.repeat(graph.edges().information[:1], n, axis=0), kind="loop")
    return out


def position_rmse(poses: np.ndarray, reference: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((poses[:, :2, 2] - reference[:, :2, 2]) ** 2, axis=1))))


def test_kernels_weights_are_derivatives_of_losses() -> None:
    s = np.linspace(0.01, 30.0, 400)
    for name in KERNELS:
        k = make_kernel(name, 2.0) or KERNELS["none"]()
        h = 1e-6
        numeric = (k.loss(s + h) - k.loss(s - h)) / h  # 2 d loss / d s
        np.testing.assert_allclose(k.weight(s), numeric, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(k.loss(np.array([1e-8])), 0.5e-8, rtol=1e-6, err_msg=name)


def test_tls_weights_are_binary_outside_the_transition_band() -> None:
    c2, mu = 9.0, 2.0
    w = tls_weights(np.array([0.0, mu / (mu + 1) * c2 * 0.99, (mu + 1) / mu * c2 * 1.01, 1e6]), mu, c2)
    np.testing.assert_array_equal(w, [1.0, 1.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def ten_false_loops(m3500) -> PoseGraph:
    return with_false_loops(m3500[0], 10, seed=0)


@pytest.mark.slow
def test_ten_false_loops_ruin_plain_least_squares(m3500, ten_false_loops) -> None:
    plain = optimize(ten_false_loops, solver="gn", max_iterations=8)  # its optimum is as bad; 8 iterations are enough
    assert position_rmse(plain.poses, m3500[1]) > 5.0


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["dcs", "cauchy"])
def test_ten_false_loops_robust_kernel_on_loops_recovers(kernel: str, m3500, ten_false_loops) -> None:
    robust = optimize(ten_false_loops, solver="gn", kernel={"odometry": None, "loop": make_kernel(kernel, 1.0)})
    assert position_rmse(robust.poses, m3500[1]) < 0.5


@pytest.mark.slow
def test_hundred_false_loops_gnc_tls_recovers(m3500) -> None:
    graph, clean = m3500
    corrupted = with_false_loops(graph, 100, seed=3)
    result = gnc_optimize(corrupted, loss="tls", probability=0.99, known_inliers="odometry")
    assert position_rmse(result.poses, clean) < 0.5
    is_false = np.arange(corrupted.num_edges) >= graph.num_edges
    assert not result.inliers[is_false].any()
    assert result.inliers[~is_false].mean() > 0.99
