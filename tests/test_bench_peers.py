"""scripts/bench_frontend.py --vslam-only --json (the per-round vslam measurement) and scripts/peers.py's checks, on
the built-in sample; no wall-clock assertions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sequences" / "sample"
sys.path.insert(0, str(ROOT / "scripts"))


def test_vslam_only_json_has_stage_keys():
    from vslam.odometry import STAGES

    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_frontend.py"), str(SAMPLE), "--vslam-only", "--json",
         "--frames", "8"],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["frames"] == 8
    assert set(d["stages"]) == set(STAGES)
    for key in ("median_ms", "mean_ms", "cpu_median_ms", "cpu_mean_ms"):
        assert d[key] > 0
    assert all(v["median_ms"] >= 0 for v in d["stages"].values())


def test_peer_unavailable_reasons(tmp_path):
    import peers

    assert "unknown peer" in peers.peer_unavailable("nope")
    # run_peer on a folder that is not a KITTI-odometry sequence fails with a PeerError, not a silent result.
    if peers.peer_unavailable("libviso2") is None and (peers.build_dir() / "viso2_driver").exists():
        try:
            peers.run_peer("libviso2", tmp_path / "missing", tmp_path / "out")
        except peers.PeerError as e:
            assert "LIBVISO2" in str(e)
        else:
            raise AssertionError("run_peer did not fail on a missing sequence")


def test_peer_pose_file_evaluation(tmp_path):
    import clip_views
    import peers

    seq = clip_views.write_view(clip_views.open_clip(SAMPLE), tmp_path / "view", range(6))
    gt = peers.view_ground_truth(seq)
    assert gt is not None
    ev = peers.evaluate_poses(gt, gt, seq / "times.txt")  # ground truth against itself: zero error
    assert ev["frames"] == 6 and ev["ape_rmse_m"] < 1e-9
