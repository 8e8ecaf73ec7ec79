#!/usr/bin/env python
"""Kill `vslam run` with a signal at random frames, N times, and check what it leaves (issue 16's target: 20 SIGTERM
kills, 20 valid trajectory files, 20 summaries, no stray process).

Each run: `python -m vslam run CLIP -o WORK/run_k --no-progress` as a child, the signal sent once frames.csv holds
the chosen number of rows; then: exit status (143 for SIGTERM, 130 for SIGINT), both trajectory files parse with one
pose per frame of summary.json (interrupted: true), keyframes.g2o parses, no *.partial* file is left, and none of
the run's child processes (the bundle-adjustment worker) is still running.

    python scripts/sigterm_kills.py [CLIP] [--runs 20] [--signal TERM] [--seed S] [--work /tmp/vslam-kills]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sequences" / "sample"


def children(pid: int) -> list[int]:
    """Process ids whose parent is `pid` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                continue
    return out


def running(pid: int) -> bool:
    """True when process `pid` exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def kill_run_at_frame(clip: Path, out: Path, frame: int, sig: int, timeout: float = 120.0
                      ) -> tuple[int, list[int], list[int], str]:
    """Start `vslam run CLIP -o OUT`, send `sig` once frames.csv holds `frame` rows (or after 240 s); returns (exit
    status, the run's child processes seen before the signal still alive after it ended, those children, stderr)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "vslam", "run", str(clip), "-o", str(out), "--no-progress"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    csv = out / "frames.csv"
    deadline = time.monotonic() + 240
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if csv.read_text().count("\n") - 1 >= frame:
                break
        except OSError:
            pass
        time.sleep(0.005)
    kids = children(proc.pid)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=timeout)
    time.sleep(0.1)
    return proc.returncode, [c for c in kids if running(c)], kids, err


def kill_once(clip: Path, out: Path, frame: int, sig: int) -> dict:
    """One run killed by `sig` once `frame` frames are done; the checks' results as a dict."""
    sys.path.insert(0, str(ROOT))
    from vslam.backend import read_g2o
    from vslam.trajectory import read_kitti, read_tum

    status, stray, kids, _ = kill_run_at_frame(clip, out, frame, sig, timeout=300)
    res = {"frame": frame, "status": status, "stray": stray, "children": kids}
    try:
        summary = json.loads((out / "summary.json").read_text())
        kitti, tum = read_kitti(out / "trajectory.kitti.txt"), read_tum(out / "trajectory.tum")
        graph = read_g2o(out / "keyframes.g2o")
        res.update(frames=summary["frames"], interrupted=summary["interrupted"], poses=len(kitti),
                   trajectory_ok=len(kitti) == len(tum) == summary["frames"], summary_ok=summary["interrupted"],
                   graph_nodes=graph.num_nodes, graph_ok=graph.num_nodes == summary["keyframes"],
                   partial_left=[p.name for p in out.glob("*.partial*")])
    except Exception as exc:  # noqa: BLE001 - any failure to read an output is what this script reports
        res["error"] = f"{type(exc).__name__}: {exc}; stderr: {err.strip()[-300:]}"
    return res


def main(argv: list[str] | None = None) -> int:
    """Run the kills and print one line each and a total; exit 1 when any check failed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clip", nargs="?", default=str(SAMPLE), help="sequence (default: the built-in sample)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--signal", default="TERM", choices=("TERM", "INT"))
    ap.add_argument("--seed", type=int, default=None, help="seed of the random frames (default: random)")
    ap.add_argument("--max-frame", type=int, default=150, help="frames are drawn from 1..this (default 150)")
    ap.add_argument("--work", default="/tmp/vslam-kills")
    args = ap.parse_args(argv)
    sig = getattr(signal, f"SIG{args.signal}")
    expected = 128 + int(sig)
    rng = random.Random(args.seed)
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    ok_count = 0
    for k in range(args.runs):
        frame = rng.randint(1, args.max_frame)
        r = kill_once(Path(args.clip), work / f"run_{k:02d}", frame, sig)
        ok = ("error" not in r and r["status"] == expected and not r["stray"] and r["trajectory_ok"]
              and r["summary_ok"] and r["graph_ok"] and not r["partial_left"])
        ok_count += ok
        print(f"run {k:2d}: signal at frame {frame:3d}: exit {r['status']}, "
              + (r["error"] if "error" in r else
                 f"{r['poses']} poses, summary frames {r['frames']} interrupted {r['interrupted']}, "
                 f"graph {r['graph_nodes']} keyframes, children {r['children']} stray {r['stray']}")
              + ("" if ok else "  <- FAILED"), flush=True)
    print(f"{ok_count}/{args.runs} runs: exit {expected}, valid trajectories, summaries and graphs, no stray process")
    return 0 if ok_count == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
