#!/usr/bin/env python3
"""The batch engine's overhead and throughput (issue 17): the same jobs run one after the other with `vslam run`
(one process each, as a shell loop would) and as `vslam batch --workers 1` and `--workers 2`, in the same run.

    python scripts/bench_batch.py [--rounds N] [--max-frames N] [--work DIR] [--no-shared]

Plan: KITTI raw 2011_09_26 drive 0001 (with its ground truth), KITTI odometry S2 (with the stored peers' rows) and
the built-in sample, x 2 configurations (defaults; `frontend.features.n_features: 1000`). Each round runs the
three ways in turn (the order rotates per round); printed: wall-clock seconds of each, the ratios
batch(1 worker) / sequential (the engine's overhead; target <= 1.05) and sequential / batch(2 workers) (the
throughput gain; target >= 1.3), the median (min-max) over rounds, the load average, and whether every job's
trajectory is byte-identical across the three ways (it must be). Wall-clock ratios only mean something on a quiet
machine: run the same command there.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views as cv  # noqa: E402

ROOT = cv.ROOT
CONFIGS = {"default": {}, "fewer": {"frontend": {"features": {"n_features": 1000}}}}


def sequences(use_shared: bool) -> list[dict]:
    """The plan's sequences (name, path, gt, peers) present on this machine."""
    seqs = []
    if use_shared and not cv.shared_data_missing():
        peers = cv.DATA / "peers"
        seqs.append({"name": "raw0001", "path": cv.RAW_0001, "gt": cv.RAW_0001_GT,
                     "peers": {"LIBVISO2": peers / "libviso2_kitti_raw_0001.kitti.txt",
                               "ORB-SLAM3": peers / "orbslam3_kitti_raw_0001.kitti.txt"}})
        seqs.append({"name": "S2", "path": cv.S2, "gt": None,
                     "peers": {"LIBVISO2": peers / "libviso2_kitti_S2.kitti.txt",
                               "ORB-SLAM3": peers / "orbslam3_kitti_S2.kitti.txt"}})
    seqs.append({"name": "sample", "path": cv.SAMPLE, "gt": None, "peers": {}})
    return seqs


def write_plan(work: Path, seqs: list[dict], max_frames: int) -> Path:
    """PLAN.yaml of the benchmark, and one config YAML per configuration (for the sequential `vslam run`s)."""
    import yaml

    for name, over in CONFIGS.items():
        cfg = dict(over)
        if max_frames:
            cfg["run"] = {"max_frames": max_frames}
        (work / f"{name}.yaml").write_text(yaml.safe_dump(cfg))
    plan = {"sequences": [{"path": str(s["path"]), "name": s["name"], **({"gt": str(s["gt"])} if s["gt"] else {}),
                           **({"peers": {k: str(v) for k, v in s["peers"].items()}} if s["peers"] else {})}
                          for s in seqs],
            "configs": {name: {"config": str(work / f"{name}.yaml")} for name in CONFIGS}}
    path = work / "plan.yaml"
    path.write_text(yaml.safe_dump(plan, sort_keys=False))
    return path


def env() -> dict:
    """The environment of the child processes: this tree's vslam first on the path."""
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def run_sequential(work: Path, seqs: list[dict], out: Path) -> float:
    """Every job as its own `vslam run` process, one after the other; wall-clock seconds."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    for name in CONFIGS:
        for s in seqs:
            cmd = [sys.executable, "-m", "vslam", "run", str(s["path"]), "-o", str(out / name / s["name"]),
                   "--config", str(work / f"{name}.yaml"), "--no-progress"]
            if s["gt"]:
                cmd += ["--gt", str(s["gt"])]
            subprocess.run(cmd, check=True, cwd=ROOT, env=env(), stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def run_batch(plan: Path, out: Path, workers: int) -> float:
    """`vslam batch PLAN -o OUT --workers N` (leaderboard included); wall-clock seconds."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "vslam", "batch", str(plan), "-o", str(out), "--workers", str(workers),
                    "--no-progress"], check=True, cwd=ROOT, env=env(), stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def same_trajectories(outs: list[Path], seqs: list[dict]) -> bool:
    """True when every job's trajectory.kitti.txt and trajectory.tum are byte-identical in all `outs`."""
    for name in CONFIGS:
        for s in seqs:
            for f in ("trajectory.kitti.txt", "trajectory.tum"):
                ref = (outs[0] / name / s["name"] / f).read_bytes()
                if any((o / name / s["name"] / f).read_bytes() != ref for o in outs[1:]):
                    print(f"differs: {name}/{s['name']}/{f}")
                    return False
    return True


def main() -> int:
    """Run the rounds and print the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--max-frames", type=int, default=0, help="limit every job to N frames (0: all)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/vslam-bench-batch"))
    ap.add_argument("--no-shared", action="store_true", help="only the built-in sample")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    seqs = sequences(not a.no_shared)
    plan = write_plan(a.work, seqs, a.max_frames)
    print(f"{len(seqs)} sequences x {len(CONFIGS)} configurations = {len(seqs) * len(CONFIGS)} jobs; plan {plan}")
    ways = ("sequential", "batch-1", "batch-2")
    times: dict[str, list[float]] = {w: [] for w in ways}
    loads = []
    identical = True
    print(f"{'round':<7}{'sequential s':>14}{'batch w1 s':>12}{'batch w2 s':>12}{'w1/seq':>9}{'seq/w2':>9}{'load':>7}")
    for r in range(a.rounds):
        order = ways[r % 3:] + ways[: r % 3]
        t: dict[str, float] = {}
        for w in order:
            out = a.work / w
            t[w] = run_sequential(a.work, seqs, out) if w == "sequential" else run_batch(plan, out, int(w[-1]))
        identical &= same_trajectories([a.work / w for w in ways], seqs)
        for w in ways:
            times[w].append(t[w])
        loads.append(os.getloadavg()[0])
        print(f"{r + 1:<7}{t['sequential']:>14.1f}{t['batch-1']:>12.1f}{t['batch-2']:>12.1f}"
              f"{t['batch-1'] / t['sequential']:>9.3f}{t['sequential'] / t['batch-2']:>9.3f}{loads[-1]:>7.2f}")
    over = np.array(times["batch-1"]) / np.array(times["sequential"])
    gain = np.array(times["sequential"]) / np.array(times["batch-2"])
    print(f"\nbatch --workers 1 / sequential vslam run: {np.median(over):.3f} ({over.min():.3f}-{over.max():.3f}) "
          f"(target <= 1.05)")
    print(f"sequential / batch --workers 2 (throughput): {np.median(gain):.3f} ({gain.min():.3f}-{gain.max():.3f}) "
          f"(target >= 1.3)")
    print(f"trajectories byte-identical across the three ways: {identical}")
    print(f"leaderboard: {a.work / 'batch-2' / 'leaderboard.md'}")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
