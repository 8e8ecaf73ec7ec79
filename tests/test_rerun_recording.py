"""The Rerun recording of a run (`vslam run --rerun FILE.rrd`): written, read back with the SDK (entity paths, one
camera pose per frame equal to the streamed trajectory), and the install hint when the SDK is missing."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.conftest import ROOT

N_FRAMES = 12


def _rerun():
    return pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install 'vslam[viz]'): the recording "
                               "test needs it")


def _read_back(path) -> dict[str, dict]:
    """Per entity path: the frame indices it was logged at and its record batches, read with rerun.chunk."""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    for chunk in RrdReader(path).store().stream():
        e = out.setdefault(str(chunk.entity_path), {"frames": set(), "batches": []})
        batch = chunk.to_record_batch()
        if "frame" in batch.schema.names:
            e["frames"].update(int(v) for v in batch.column("frame").to_pylist() if v is not None)
        e["batches"].append(batch)
    return out


def test_rrd_is_written_and_read_back(tmp_path, capsys):
    _rerun()
    from vslam.cli import main
    from vslam.trajectory.io import read_kitti

    rrd = tmp_path / "run.rrd"
    out = tmp_path / "out"
    assert main(["run", str(ROOT / "sequences" / "sample"), "-o", str(out), "--max-frames", str(N_FRAMES),
                 "--no-progress", "--rerun", str(rrd)]) == 0
    assert f"rerun {rrd}" in capsys.readouterr().out
    ent = _read_back(rrd)
    for path in ("/world", "/world/camera", "/world/camera/image", "/world/camera/image/features",
                 "/world/trajectory", "/world/trajectory_corrected"):
        assert path in ent, sorted(ent)
    assert ent["/world/camera"]["frames"] == set(range(N_FRAMES))
    assert ent["/world/camera/image/features"]["frames"] == set(range(N_FRAMES))
    kf_entities = [p for p in ent if p.startswith("/world/map/kf_")]
    assert len(kf_entities) >= 2
    # The logged camera centres are the trajectory's (no loop in 12 frames: the streamed poses are final).
    cols = [c for b in ent["/world/camera"]["batches"] for c in b.schema.names if c.endswith("translation")]
    t = np.concatenate([np.array(b.column(cols[0]).to_pylist(), dtype=object) for b in ent["/world/camera"]["batches"]])
    t = np.array([np.ravel(np.array(v, dtype=float)) for v in t])
    np.testing.assert_allclose(t, read_kitti(out / "trajectory.kitti.txt").positions, atol=1e-5)


def test_missing_sdk_says_how_to_install(tmp_path, monkeypatch, capsys):
    from vslam.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    assert main(["run", str(ROOT / "sequences" / "sample"), "-o", str(tmp_path / "o"), "--max-frames", "2",
                 "--no-progress", "--rerun", str(tmp_path / "x.rrd")]) == 2
    assert "pip install 'vslam[viz]'" in capsys.readouterr().err
