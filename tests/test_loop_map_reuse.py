"""Map reuse after a loop closure (loop.correct_map): the built-in sample driven once around its block and then
over its first 60 frames again. Oracle: the sample's exact ground truth, and the same run without the correction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from vslam.config import Config
from vslam.datasets import open_sequence
from vslam.pipeline import run_pipeline
from vslam.trajectory.io import read_kitti

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import clip_views  # noqa: E402

N_AGAIN = 60


def _ape(est: np.ndarray, gt: np.ndarray) -> float:
    from vslam.evaluation.alignment import umeyama

    R, t, _ = umeyama(est[:, :3, 3], gt[:, :3, 3])
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] @ R.T + t - gt[:, :3, 3]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(without, with) the map correction: frames csv columns and trajectory, on sample frames 0-199, 0-59."""
    tmp = tmp_path_factory.mktemp("reuse")
    seq = clip_views.open_clip(clip_views.SAMPLE)
    frames = np.r_[np.arange(len(seq)), np.arange(N_AGAIN)]
    view = clip_views.write_view(seq, tmp / "view", frames)
    gt = read_kitti(view.parent.parent / "poses" / "00.txt").poses
    out = {}
    for name, correct in (("plain", False), ("reuse", True)):
        cfg = Config()
        cfg.run.progress = False
        cfg.run.export_map = cfg.run.export_colmap = False
        cfg.loop.correct_map = correct
        cfg.frontend.map.ba_fixed_keyframes = 4 if correct else 2
        cfg.frontend.map.revisit_keyframe_rule = correct
        run_pipeline(open_sequence(view), tmp / name, cfg)
        from vslam.outputs import read_frame_log

        out[name] = (read_frame_log(tmp / name / "frames.csv"), read_kitti(tmp / name / "trajectory.kitti.txt").poses)
    return out, gt, len(seq)


@pytest.mark.slow
def test_revisit_after_the_loop_reuses_the_map(runs):
    """After the loop is closed and the map corrected, the second pass over frames 0-59 adds at most half the
    keyframes the first pass made (measured: 6 of 19, the frame-count rule's one per 10 frames; without the
    correction 18), tracks every frame, and the whole run's APE stays within 0.05 m of the exact ground truth (the
    uncorrected run's too)."""
    out, gt, n = runs
    first = {k: int(fr["keyframe"][:N_AGAIN].sum()) for k, (fr, _) in out.items()}
    again = {k: int(fr["keyframe"][n + 1:].sum()) for k, (fr, _) in out.items()}  # frame n: the jump back to 0
    assert again["plain"] >= 0.6 * first["plain"], (first, again)
    assert again["reuse"] <= first["reuse"] / 2, (first, again)
    fr, est = out["reuse"]
    assert np.all(fr["status"][n + 1:] == "ok")
    assert _ape(est, gt) <= 0.05 and _ape(out["plain"][1], gt) <= 0.05
