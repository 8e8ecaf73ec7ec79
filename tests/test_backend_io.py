"""g2o / TORO reading and writing: the same cost function as gtsam.readG2o, round trips, clear errors."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from conftest import data_path
from vslam.backend.g2o_io import read_g2o, write_g2o
from vslam.backend.gauss_newton import graph_cost
from vslam.backend.graph import PoseGraph
from vslam.errors import VslamError

GRAPHS = {"sphere2500": 3, "parking-garage": 3, "smallGrid3D": 3, "intel": 2, "M3500": 2}


@pytest.mark.parametrize("name", list(GRAPHS))
def test_initial_cost_equals_gtsam_readg2o(name: str) -> None:
    path = data_path("posegraphs", f"{name}.g2o")
    graph = read_g2o(path)
    g, v = gtsam.readG2o(str(path), GRAPHS[name] == 3)
    assert graph.num_nodes == v.size() and graph.num_edges == g.size()
    ours, theirs = graph_cost(graph), g.error(v)
    assert ours == pytest.approx(theirs, rel=1e-9)


def test_full_information_matrix_is_permuted_like_gtsam(tmp_path: Path) -> None:
    p = tmp_path / "dense_info.g2o"
    upper = " ".join(str(11 + r * 10 + c + 0.5 * (r == c) * 200) for r in range(6) for c in range(r, 6))
    p.write_text(
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0.2 0 0.1 0 0 0.995\n"
        f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {upper}\n"
    )
    graph = read_g2o(p)
    g, v = gtsam.readG2o(str(p), True)
    R = g.at(0).noiseModel().R()
    np.testing.assert_allclose(graph.edges().information[0], R.T @ R, rtol=1e-10)
    assert graph_cost(graph) == pytest.approx(g.error(v), rel=1e-10)


def test_missing_vertices_start_from_odometry_composition(tmp_path: Path) -> None:
    p = tmp_path / "edges_only.g2o"
    info = "1 0 0 1 0 1"
    p.write_text(f"EDGE_SE2 0 1 1 0 0.1 {info}\nEDGE_SE2 1 2 1 0 0.1 {info}\nEDGE_SE2 0 2 2 0 0.3 {info}\n")
    graph = read_g2o(p)
    _, v = gtsam.readG2o(str(p), False)
    for nid in range(3):
        np.testing.assert_allclose(graph.pose(nid), v.atPose2(nid).matrix(), atol=1e-12)
    assert graph.edges().is_loop.tolist() == [False, False, True]


def test_toro_information_order(tmp_path: Path) -> None:
    p = tmp_path / "toro.graph"
    # TORO: I11 I12 I22 I33 I13 I23.
    p.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 11 12 22 33 13 23\n")
    info = read_g2o(p).edges().information[0]
    np.testing.assert_array_equal(info, [[11, 12, 13], [12, 22, 23], [13, 23, 33]])


@pytest.mark.parametrize("name", ["smallGrid3D", "intel"])
def test_write_read_round_trip(name: str, tmp_path: Path) -> None:
    graph = read_g2o(data_path("posegraphs", f"{name}.g2o"))
    graph.fix(graph.node_ids[0])
    out = tmp_path / "out.g2o"
    write_g2o(out, graph)
    again = read_g2o(out)
    assert again.fixed_ids == [graph.node_ids[0]]
    np.testing.assert_allclose(again.poses, graph.poses, atol=1e-12)
    np.testing.assert_allclose(again.edges().information, graph.edges().information, rtol=1e-12)
    np.testing.assert_allclose(again.edges().measurements, graph.edges().measurements, atol=1e-12)
    assert graph_cost(again) == pytest.approx(graph_cost(graph), rel=1e-12)


def test_add_node_add_edge_interface() -> None:
    g = PoseGraph(3)
    g.add_node(10, np.eye(4), fixed=True)
    T = np.eye(4)
    T[0, 3] = 1.0
    g.add_node(11, T)
    g.add_edge(10, 11, T, np.eye(6), kind="odometry")
    assert g.num_nodes == 2 and g.num_edges == 1 and g.fixed_ids == [10]
    assert graph_cost(g) == pytest.approx(0.0, abs=1e-24)
    with pytest.raises(ValueError):
        g.add_edge(10, 11, T, np.eye(6), kind="bogus")


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0\n", ":2:"),
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 x 1 0 0 1 0 1\n", ":2:"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_XY 1 1 0\n", ":2:"),
        ("VERTEX_SE2 0 0 0 0\nFIX 7\n", ":2:"),
        ("", "no vertices"),
    ],
)
def test_garbled_file_raises_vslam_error_with_file_and_line(text: str, fragment: str, tmp_path: Path) -> None:
    p = tmp_path / "bad.g2o"
    p.write_text(text)
    with pytest.raises(VslamError) as info:
        read_g2o(p)
    assert str(p) in str(info.value) and fragment in str(info.value)


def test_missing_file_raises_vslam_error(tmp_path: Path) -> None:
    with pytest.raises(VslamError, match="not found"):
        read_g2o(tmp_path / "nope.g2o")


def test_graph_without_fixed_node_holds_the_first() -> None:
    from vslam.backend.gauss_newton import optimize

    g = PoseGraph(2)
    for k in range(4):
        g.add_node(k, np.eye(3))
    Z = np.array([[1.0, 0, 1], [0, 1, 0], [0, 0, 1]])
    for k in range(3):
        g.add_edge(k, k + 1, Z, np.eye(3))
    g.add_edge(0, 3, np.array([[1.0, 0, 3], [0, 1, 0], [0, 0, 1]]), np.eye(3), kind="loop")
    result = optimize(g)
    np.testing.assert_allclose(result.poses[0], np.eye(3))
    np.testing.assert_allclose(result.poses[:, 0, 2], [0, 1, 2, 3], atol=1e-9)
    assert result.final_cost == pytest.approx(0.0, abs=1e-18)
