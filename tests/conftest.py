"""Shared fixtures: the reference data folder ../shared/data (or $VSLAM_DATA), skipping clearly when absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VSLAM_DATA", ROOT.parent / "shared" / "data"))


def data_path(*parts: str) -> Path:
    """Path inside the reference data folder; skips the calling test when it is missing."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"reference data {p} not found (expected ../shared/data next to the project, or set VSLAM_DATA)")
    return p


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The reference data folder; skips when absent."""
    return data_path()


def run_quietly(seq_path: Path, out: Path, gt: Path | None = None, max_frames: int = 0, loop_closure: bool = True):
    """(sequence, RunSummary) of `vslam run` with the default config, no progress bar, optionally fewer frames or
    without loop closure."""
    from vslam.config import Config
    from vslam.datasets import open_sequence
    from vslam.pipeline import run_pipeline

    seq = open_sequence(seq_path, gt=gt)
    cfg = Config()
    cfg.run.progress = False
    cfg.run.max_frames = max_frames
    cfg.run.loop_closure = loop_closure
    return seq, run_pipeline(seq, out, cfg)


@pytest.fixture(scope="session")
def s2_run(tmp_path_factory):
    """(sequence, RunSummary) of `vslam run` with defaults on KITTI odometry S2 (51 frames), shared by the modules
    that check its accuracy and compare runs with it."""
    return run_quietly(data_path("kitti_odometry", "sequences", "S2"), tmp_path_factory.mktemp("s2"))


@pytest.fixture(scope="session")
def sample_run_40(tmp_path_factory):
    """(sequence, RunSummary) of `vslam run` on the first 40 frames of the built-in sample, without evaluation (a
    run as a user without ground truth gets it), shared by the report and dense-mesh tests."""
    from vslam.config import Config
    from vslam.datasets import open_sequence
    from vslam.pipeline import run_pipeline

    seq = open_sequence(ROOT / "sequences" / "sample")
    cfg = Config()
    cfg.run.progress = False
    cfg.run.max_frames = 40
    cfg.run.evaluate = False
    return seq, run_pipeline(seq, tmp_path_factory.mktemp("sample40"), cfg)
