"""Chordal initialisation: from an uninformative start plain GN fails, chordal + GN reaches GTSAM's optimum."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from vslam.backend.chordal import chordal_initialization
from vslam.backend.g2o_io import read_g2o
from vslam.backend.gauss_newton import optimize

REFERENCE = {"sphere2500": 675.7009629, "M3500": 68.9574}


@pytest.mark.parametrize("name", list(REFERENCE))
def test_chordal_then_gauss_newton_reaches_the_optimum_from_identity_poses(name: str) -> None:
    graph = read_g2o(data_path("posegraphs", f"{name}.g2o"))
    graph.fix(graph.node_ids[0])
    blank = graph.with_poses(np.broadcast_to(np.eye(graph.matrix_size), graph.poses.shape))
    plain = optimize(blank, max_iterations=6)
    assert plain.final_cost > 10 * REFERENCE[name]  # identity poses are a bad start for plain GN
    init = chordal_initialization(blank)
    np.testing.assert_allclose(init[0], graph.poses[0], atol=1e-12)  # the fixed node stays put
    R = init[:, : graph.dim, : graph.dim]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(graph.dim), R.shape), atol=1e-10)
    result = optimize(blank.with_poses(init), max_iterations=15)
    assert result.final_cost == pytest.approx(REFERENCE[name], rel=1e-6)
    assert result.iterations <= 5
