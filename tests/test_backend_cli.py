"""`vslam optimize`: iteration table, JSON last line, g2o output, both back-ends, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import data_path
from vslam.backend.g2o_io import read_g2o
from vslam.backend.gauss_newton import graph_cost
from vslam.cli import main


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("backend", ["own", "gtsam"])
def test_optimize_intel_json_and_output(backend: str, tmp_path: Path, capsys) -> None:
    src = data_path("posegraphs", "intel.g2o")
    out = tmp_path / "intel_opt.g2o"
    code, stdout, _ = run_cli(["optimize", str(src), "-o", str(out), "--backend", backend, "--json"], capsys)
    assert code == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["initial_cost"] == pytest.approx(276.997898, rel=1e-6)
    assert summary["final_cost"] == pytest.approx(22.502117, rel=1e-6)
    assert summary["converged"] is True and summary["iterations"] >= 1 and summary["solve_seconds"] > 0
    assert "iter" in stdout  # the iteration table
    written = read_g2o(out)
    assert graph_cost(written) == pytest.approx(summary["final_cost"], rel=1e-9)


def test_optimize_with_kernel_and_chordal_init(tmp_path: Path, capsys) -> None:
    src = data_path("posegraphs", "smallGrid3D.g2o")
    code, stdout, _ = run_cli(
        ["optimize", str(src), "--solver", "lm", "--kernel", "huber", "--kernel-width", "3", "--init", "chordal",
         "--json"], capsys)
    assert code == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["final_cost"] < summary["initial_cost"]


def test_missing_and_garbled_files_exit_2_naming_the_file(tmp_path: Path, capsys) -> None:
    code, _, err = run_cli(["optimize", str(tmp_path / "missing.g2o")], capsys)
    assert code == 2 and "missing.g2o" in err
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0\n")
    code, _, err = run_cli(["optimize", str(bad)], capsys)
    assert code == 2 and f"{bad}:2:" in err
