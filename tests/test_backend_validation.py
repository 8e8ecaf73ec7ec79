"""Reading validates every edge: information matrices repaired or refused, hostile files refused with the file and
line, graphs in pieces anchored; a cost that cannot go negative; a clear message for a singular system."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import data_path
from vslam.backend.g2o_io import GraphWarning, read_g2o, read_g2o_checked, write_g2o
from vslam.backend.gauss_newton import graph_cost, optimize
from vslam.backend.graph import PoseGraph
from vslam.backend.information import check_information, project_to_positive_definite, sqrt_information
from vslam.backend.synthetic_graphs import office_grid_3d
from vslam.cli import main
from vslam.errors import VslamError

SE2_INFO = "1 0 0 1 0 1"
SE3_INFO = " ".join("1" if r == c else "0" for r in range(6) for c in range(r, 6))


def write(tmp_path: Path, text: str, name: str = "g.g2o") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def cli(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


# -- information matrices --------------------------------------------------------------------------------------
def test_projection_floors_eigenvalues_and_keeps_eigenvectors() -> None:
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    lam = np.array([-3.0, -1e-9, 0.0, 2.0, 50.0, 1000.0])
    M = (Q * lam) @ Q.T
    P = project_to_positive_definite(M[None])[0]
    # Closed form: same eigenvectors, eigenvalues max(λ, 1e-6 λ_max).
    expected = (Q * np.maximum(lam, 1e-3)) @ Q.T
    np.testing.assert_allclose(P, expected, atol=1e-12 * 1000)
    assert check_information(P[None]).ok and not check_information(M[None]).ok


def test_positive_definite_benchmark_matrices_are_not_touched() -> None:
    # parking-garage's matrices reach a smallest/largest eigenvalue ratio of 3.7e-10: positive definite, kept.
    graph, report = read_g2o_checked(data_path("posegraphs", "parking-garage.g2o"))
    assert report.repaired_edges == [] and report.warnings == []
    assert check_information(graph.edges().information).eigenvalue_ratio.min() < 1e-9


def test_vectorised_cholesky_equals_lapack_and_flags_indefinite() -> None:
    rng = np.random.default_rng(1)
    A = rng.standard_normal((50, 6, 6))
    info = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    info[7] = np.diag([1.0, 1, 1, 1, 1, -1e-3])
    R, failed = sqrt_information(info)
    assert np.flatnonzero(failed).tolist() == [7]
    ok = ~failed
    np.testing.assert_allclose(R[ok], np.swapaxes(np.linalg.cholesky(info[ok]), 1, 2), atol=1e-12)


@pytest.fixture(scope="module")
def office(tmp_path_factory) -> tuple[Path, PoseGraph]:
    """A generated 3-D graph (600 poses) whose file holds indefinite information matrices (rounded singular ones)."""
    path = tmp_path_factory.mktemp("office") / "office600.g2o"
    write_g2o(path, office_grid_3d(600, seed=0, size=5))
    return path, office_grid_3d(600, seed=0, size=5)


def test_indefinite_information_is_repaired_with_one_warning(office) -> None:
    path, source = office
    raw = check_information(source.edges().information)
    assert raw.not_positive_definite.sum() > 100  # the generated file really is hostile
    with pytest.warns(GraphWarning) as record:
        graph = read_g2o(path)
    assert len(record) == 1
    message = str(record[0].message)
    assert f"{int(raw.not_positive_definite.sum())} of {source.num_edges} edges" in message and "lines " in message
    assert check_information(graph.edges().information).ok
    # The raw quadratic form goes negative along a negative eigenvector; the repaired cost never does.
    k = int(np.flatnonzero(raw.eigenvalue_ratio < 0)[0])
    lam, V = np.linalg.eigh(source.edges().information[k])
    assert V[:, 0] @ source.edges().information[k] @ V[:, 0] < 0
    assert V[:, 0] @ graph.edges().information[k] @ V[:, 0] > 0


def test_repaired_3d_graph_reaches_gtsam_lm_on_the_same_matrices(office) -> None:
    from vslam.backend.gtsam_backend import optimize_gtsam

    path, _ = office
    graph, report = read_g2o_checked(path)
    graph.fix(graph.node_ids[0])
    ours = optimize(graph, solver="gn")
    theirs = optimize_gtsam(graph, solver="lm", relative_tolerance=1e-10, absolute_tolerance=1e-10,
                            max_iterations=200)
    assert ours.converged and ours.final_cost >= 0.0
    assert ours.final_cost == pytest.approx(theirs.final_cost, rel=1e-6)
    gap = np.linalg.norm(ours.poses[:, :3, 3] - theirs.poses[:, :3, 3], axis=1)
    assert gap.max() < 1e-3  # metres


def test_strict_refuses_indefinite_information_exit_2(office, capsys) -> None:
    path, _ = office
    code, _, err = cli(["optimize", str(path), "--strict"], capsys)
    assert code == 2 and str(path) in err and "not positive definite" in err and len(err.strip().splitlines()) == 1
    code, out, err = cli(["optimize", str(path), "--report"], capsys)
    assert code == 0 and "vslam: warning:" in err and "edges repaired on reading: " in out


def test_graph_built_with_indefinite_information_is_refused_not_minimised() -> None:
    g = PoseGraph(2)
    g.add_nodes(np.arange(2), np.stack([np.eye(3), np.eye(3)]))
    g.add_edge(0, 1, np.eye(3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(VslamError, match="not positive definite"):
        optimize(g)
    with pytest.raises(VslamError, match="0 -> 1"):
        graph_cost(g)


# -- hostile files -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, fragment",
    [
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 7 1 0 0 " + SE2_INFO + "\n", ":2: edge 0 -> 7 refers to vertex 7"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n", ":2: vertex 0 defined twice (first at line 1)"),
        ("VERTEX_SE2 0 0 nan 0\n", ":1:"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 inf 0 1\n", ":3:"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1.5 1 0 0\n", ":2: VERTEX_SE2 needs integer node ids"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 0 0 0 0 0 0\n", ":3: the edge's information"),
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\n", ":1: VERTEX_SE3:QUAT has a zero quaternion"),
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0\n", ":2: EDGE_SE2 needs 11 numbers"),
        ("# only a comment\n\n", "no vertices or edges"),
    ],
)
def test_hostile_files_exit_2_with_file_and_line(text: str, fragment: str, tmp_path: Path, capsys) -> None:
    p = write(tmp_path, text)
    with pytest.raises(VslamError) as info:
        read_g2o(p)
    assert str(p) in str(info.value) and fragment in str(info.value)
    code, _, err = cli(["optimize", str(p)], capsys)
    assert code == 2 and fragment in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_self_loops_are_dropped_with_a_warning(tmp_path: Path, capsys) -> None:
    p = write(tmp_path, f"VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 {SE2_INFO}\n"
                        f"EDGE_SE2 1 1 0.5 0 0 {SE2_INFO}\n")
    graph, report = read_g2o_checked(p)
    assert graph.num_edges == 1 and report.self_loop_lines == [4]
    assert "self-loop" in report.warnings[0] and "lines 4" in report.warnings[0]
    code, _, err = cli(["optimize", str(p), "--strict"], capsys)
    assert code == 2 and "self-loop" in err


def test_graph_in_pieces_anchors_each_piece_at_its_first_node(tmp_path: Path, capsys) -> None:
    # Two chains, no edge between them; without an anchor the second one's poses are undefined (singular H).
    lines = [f"VERTEX_SE2 {n} {n} 0 0" for n in (0, 1, 2, 10, 11)]
    lines += [f"EDGE_SE2 {a} {b} 1 0 0.01 {SE2_INFO}" for a, b in ((0, 1), (1, 2), (10, 11))]
    p = write(tmp_path, "\n".join(lines) + "\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        graph = read_g2o(p)
    assert len(caught) == 1 and "2 pieces" in str(caught[0].message) and "0, 10" in str(caught[0].message)
    assert graph.fixed_ids == [0, 10]
    result = optimize(graph)
    assert result.converged
    np.testing.assert_allclose(result.poses[graph.index_of(10)], graph.pose(10))  # the anchor stays
    code, out, err = cli(["optimize", str(p), "--json"], capsys)
    assert code == 0 and "2 pieces" in err


def test_unanchored_node_gives_a_clear_singular_system_message() -> None:
    g = PoseGraph(2)
    g.add_nodes(np.arange(4), np.stack([np.eye(3)] * 4))
    g.add_edge(0, 1, np.eye(3), np.eye(3))
    g.add_edge(2, 3, np.eye(3), np.eye(3))  # a second piece with no fixed node
    g.fix(0)
    with pytest.raises(VslamError, match=r"singular: 2 node\(s\) \(2, 3\) are not connected"):
        optimize(g)


def test_edges_only_file_still_composes_like_gtsam(tmp_path: Path) -> None:
    # No VERTEX line at all: the documented gtsam.readG2o behaviour, no error.
    p = write(tmp_path, f"EDGE_SE2 0 1 1 0 0.1 {SE2_INFO}\nEDGE_SE2 1 2 1 0 0.1 {SE2_INFO}\n")
    graph, report = read_g2o_checked(p)
    assert graph.num_nodes == 3 and report.warnings == []


def test_se3_and_toro_edges_are_validated_too(tmp_path: Path) -> None:
    bad_se3 = SE3_INFO.split()
    bad_se3[0] = "-1"  # the first diagonal entry negative: indefinite
    p = write(tmp_path, "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                        f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {' '.join(bad_se3)}\n", "se3.g2o")
    _, report = read_g2o_checked(p)
    assert report.repaired_lines == [3]
    toro = write(tmp_path, "VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 1 2 1 1 0 0\n", "toro.graph")
    _, report = read_g2o_checked(toro)  # I11 I12 I22 = 1 2 1: indefinite
    assert report.repaired_lines == [3]
    with pytest.raises(VslamError, match="strict"):
        read_g2o_checked(toro, strict=True)
