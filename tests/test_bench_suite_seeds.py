"""scripts/bench_suite.py --seeds: each row's figures are the means over the seeds' runs, the targets re-checked on
the means (no runs here: the result dicts are given)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import bench_suite  # noqa: E402


def row(ape: float, sim3: float, ratio: float, keyframes: int, error: str | None = None) -> dict:
    """A real raw 0001 row as run_row returns it."""
    return {"row": "raw0001", "kind": "real", "static": False, "frames": 108, "gt_path_m": 106.9, "ape_se3_m": ape,
            "ape_sim3_m": sim3, "path_ratio": ratio, "keyframes": keyframes, "error": error, "notes": []}


def test_mean_over_seeds_averages_numbers_and_rechecks_targets():
    seeds = [[row(0.046, 0.045, 0.999, 104)], [row(0.056, 0.046, 1.001, 106)]]
    (m,) = bench_suite.mean_over_seeds(seeds)
    assert m["ape_se3_m"] == pytest.approx(0.051)
    assert m["path_ratio"] == pytest.approx(1.000)
    assert m["keyframes"] == pytest.approx(105)
    assert m["row"] == "raw0001" and m["kind"] == "real" and m["static"] is False
    # One seed alone met raw 0001's 0.05 m target; their mean does not.
    assert m["fails"] == "APE>0.05m"
    assert bench_suite.row_failures(seeds[0][0]) == []


def test_a_failed_seed_is_reported():
    (m,) = bench_suite.mean_over_seeds([[row(0.046, 0.045, 0.999, 104)], [row(None, None, None, 0, "exited 1")]])
    assert m["ape_se3_m"] == pytest.approx(0.046)  # the seeds that gave a figure
    assert m["error"] == "exited 1" and m["fails"] == "run failed"


def test_mean_over_seeds_of_rows_read_back_from_csv(tmp_path):
    # Per-seed tables read back with read_csv hold strings: they are averaged all the same.
    paths = []
    for k, (ape, ratio) in enumerate(((0.046, 0.999), (0.056, 1.001))):
        paths.append(tmp_path / f"suite_seed{k}.csv")
        bench_suite.write_csv(paths[-1], [row(ape, 0.045, ratio, 104 + 2 * k)])
    (m,) = bench_suite.mean_over_seeds([bench_suite.read_csv(p) for p in paths])
    assert m["ape_se3_m"] == pytest.approx(0.051) and m["keyframes"] == pytest.approx(105)
    assert m["row"] == "raw0001" and m["static"] == "False" and m["fails"] == "APE>0.05m"
