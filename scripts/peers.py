"""The peer stereo VO systems (LIBVISO2, ORB-SLAM3) run beside vslam in the same benchmark run, through
`../shared/peers/run.sh` (see `../shared/peers/README.md`).

`run.sh` reads only the KITTI odometry layout: give it a view made by `clip_views.write_view` (`sequences/00` of
the view). It builds each peer on first use into `$VSLAM_PEERS_DIR` (default `~/.cache/vslam-peers`), times only
the per-frame call with the images decoded beforehand (LIBVISO2 `VisualOdometryStereo::process()`, ORB-SLAM3
`TrackStereo` with its local mapping and loop closing running in their own threads), writes
`OUT_PREFIX.kitti.txt` (one 3x4 T_w_c row per frame) and prints one JSON line last (`median_ms`, `mean_ms`, ...).

    python scripts/peers.py libviso2|orbslam3 SEQ_DIR OUT_PREFIX   # a manual check: run one peer, print its dict
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PEERS_DIR = ROOT.parent / "shared" / "peers"
RUN_SH = PEERS_DIR / "run.sh"
PEERS = ("libviso2", "orbslam3")
LABELS = {"libviso2": "LIBVISO2", "orbslam3": "ORB-SLAM3"}
# What run.sh times for each peer (the README's wording).
TIMED = {
    "libviso2": "VisualOdometryStereo::process() (one thread)",
    "orbslam3": "TrackStereo (local mapping and loop closing in their own threads)",
}
RUN_TIMEOUT_S = 1800.0  # the first ORB-SLAM3 call builds a venv from PyPI (about a minute) before running


class PeerError(RuntimeError):
    """A peer could not be built or run, or its output could not be read."""


def build_dir(env: Mapping[str, str] | None = None) -> Path:
    """Where run.sh builds the peers: $VSLAM_PEERS_DIR, else $XDG_CACHE_HOME/vslam-peers (default ~/.cache)."""
    env = os.environ if env is None else env
    if env.get("VSLAM_PEERS_DIR"):
        return Path(env["VSLAM_PEERS_DIR"])
    return Path(env.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vslam-peers"


def peer_unavailable(name: str, env: Mapping[str, str] | None = None) -> str | None:
    """Why peer `name` cannot run here (run.sh missing, peer not built and its build needs are missing, or the built
    peer does not start), else None. A build that starts but fails is reported by run_peer."""
    if name not in PEERS:
        return f"unknown peer {name!r} (known: {', '.join(PEERS)})"
    if not RUN_SH.is_file():
        return f"{RUN_SH} not found: the shared peers folder must sit beside the project"
    if shutil.which("bash") is None:
        return "bash not found (run.sh is a bash script)"
    b = build_dir(env)
    if name == "libviso2":
        if os.access(b / "viso2_driver", os.X_OK):
            return None
        if shutil.which("g++") is None:
            return f"LIBVISO2 not built in {b} and g++ not found to build it"
        if not Path("/usr/include/png.h").is_file():
            return f"LIBVISO2 not built in {b} and libpng-dev missing to build it (apt-get install -y libpng-dev)"
        return None
    py = b / "venv" / "bin" / "python"
    if py.exists():
        try:
            r = subprocess.run([str(py), "-c", "import orbslam3"], capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as e:
            return f"ORB-SLAM3 venv {b / 'venv'} does not start: {e}"
        if r.returncode == 0:
            return None
        # run.sh rebuilds a venv that cannot import orbslam3; that needs python3 -m venv and PyPI.
    if shutil.which("python3") is None:
        return f"ORB-SLAM3 not built in {b} and python3 not found to build its venv"
    r = subprocess.run(["python3", "-c", "import venv, ensurepip"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ORB-SLAM3 not built in {b} and python3 cannot make a venv (venv/ensurepip missing)"
    return None


def run_peer(name: str, seq_dir: str | Path, out_prefix: str | Path, env: Mapping[str, str] | None = None) -> dict:
    """Run peer `name` on the KITTI-odometry sequence folder `seq_dir` (image_0, image_1, calib.txt); returns run.sh's
    JSON dict (peer, frames, median_ms, mean_ms, ...) plus 'poses' (OUT_PREFIX.kitti.txt) and 'ms_file'. Raises
    PeerError naming the cause (run.sh's stderr, or the log it points to) when the peer fails."""
    if name not in PEERS:
        raise PeerError(f"unknown peer {name!r} (known: {', '.join(PEERS)})")
    if not RUN_SH.is_file():
        raise PeerError(f"{RUN_SH} not found: the shared peers folder must sit beside the project")
    out_prefix = Path(out_prefix)
    cmd = ["bash", str(RUN_SH), name, str(seq_dir), str(out_prefix)]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                           env=None if env is None else dict(env))
    except subprocess.TimeoutExpired as e:
        raise PeerError(f"{LABELS[name]}: run.sh did not finish within {RUN_TIMEOUT_S:.0f} s") from e
    if r.returncode != 0:
        tail = "\n".join((r.stderr or r.stdout).strip().splitlines()[-8:])
        raise PeerError(f"{LABELS[name]}: `{' '.join(cmd)}` exited with {r.returncode}:\n{tail}")
    lines = [ln for ln in r.stdout.strip().splitlines() if ln.strip()]
    try:
        result = json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError) as e:
        raise PeerError(f"{LABELS[name]}: run.sh printed no JSON line last (stdout: {r.stdout[-300:]!r})") from e
    if "median_ms" not in result:
        raise PeerError(f"{LABELS[name]}: run.sh's JSON has no median_ms: {result}")
    poses = Path(f"{out_prefix}.kitti.txt")
    if not poses.is_file():
        raise PeerError(f"{LABELS[name]}: run.sh wrote no pose file {poses}")
    result["poses"] = str(poses)
    result["ms_file"] = f"{out_prefix}.ms"
    return result


def view_ground_truth(seq_dir: str | Path) -> Path | None:
    """The ground-truth pose file of a view's sequence folder VIEW/sequences/00 (VIEW/poses/00.txt), or None."""
    seq_dir = Path(seq_dir)
    gt = seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt"
    return gt if gt.is_file() else None


def evaluate_poses(poses: str | Path, gt: str | Path, times: str | Path | None = None, align: str = "se3") -> dict:
    """APE of a KITTI pose file against a KITTI ground-truth file (one pose per frame, associated by index) with the
    project's evaluator: {'ape_rmse_m', 'ape_median_m', 'ape_max_m', 'frames', 'align'} (translation, metres)."""
    from vslam.evaluation import evaluate
    from vslam.trajectory import read_kitti

    g = read_kitti(gt, times)
    e = read_kitti(poses, times)
    if len(e) != len(g):
        raise PeerError(f"{poses}: {len(e)} poses for {len(g)} ground-truth poses in {gt}")
    m = evaluate(g, e, align=align, kitti=False, association="index")
    ape = m["ape"]
    return {"ape_rmse_m": float(ape["rmse"]), "ape_median_m": float(ape["median"]), "ape_max_m": float(ape["max"]),
            "frames": len(e), "align": align}


def evaluate_peer(result: dict, seq_dir: str | Path) -> dict | None:
    """evaluate_poses of a run_peer result on the view `seq_dir` (APE SE(3)), or None when the view has no ground
    truth."""
    gt = view_ground_truth(seq_dir)
    if gt is None:
        return None
    times = Path(seq_dir) / "times.txt"
    return evaluate_poses(result["poses"], gt, times if times.is_file() else None)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        print(__doc__)
        sys.exit(2)
    why = peer_unavailable(sys.argv[1])
    if why:
        print(f"{sys.argv[1]} unavailable: {why}")
        sys.exit(1)
    res = run_peer(*sys.argv[1:4])
    res["ape"] = evaluate_peer(res, sys.argv[2])
    print(json.dumps(res))
