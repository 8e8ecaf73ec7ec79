#!/usr/bin/env python
"""Front-end speed on KITTI-size frames (images preloaded): median ms per frame and per stage, next to the peers'
reference figures measured on a 2-core machine (../shared/data/README.md), as ratios.

    .venv/bin/python scripts/bench_frontend.py [SEQUENCE] [--frames N] [--config FILE]

Figures are indicative when other processes load the machine (the load average is printed with them).
Stages overlap: the right image's ORB and the stereo matching run in a worker thread while the main thread extracts
the left image and tracks the map, so "orb" is the left extraction and "stereo" the wait for the worker; the
windowed BA of the previous keyframe runs in a child process meanwhile, and "ba" is the wait for it plus applying
it; the stage medians do not add up to the frame median.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# One BLAS thread, as `vslam run` does (must be set before numpy loads): BLAS worker threads only spin on the
# front-end's small products.
from vslam.blas_threads import single_threaded_blas  # (does not load numpy)

single_threaded_blas()

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SEQ = ROOT.parent / "shared" / "data" / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"
# Median ms per frame of the tracking call, images preloaded, 2-core machine (../shared/data/README.md).
PEERS_MS = {"LIBVISO2": 30.0, "ORB-SLAM3 (tracking thread)": 55.0}
GOAL_MS = 40.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", nargs="?", default=str(DEFAULT_SEQ), help="KITTI-size stereo sequence folder")
    ap.add_argument("--frames", type=int, default=60, help="frames to process (default 60)")
    ap.add_argument("--config", default=None, help="YAML config overriding the defaults")
    args = ap.parse_args(argv)

    from vslam.config import load_config
    from vslam.datasets import open_sequence
    from vslam.frontend.odometry import STAGES, StereoOdometry

    seq = open_sequence(args.sequence)
    n = min(args.frames, len(seq))
    t0 = time.perf_counter()
    frames = [seq[i] for i in range(n)]
    load_ms = (time.perf_counter() - t0) * 1e3 / max(n, 1)
    cfg = load_config(args.config)
    vo = StereoOdometry(seq.camera, cfg.frontend)
    frame_ms, cpu_ms, stage_ms = [], [], {s: [] for s in STAGES}
    worker = vo.bundle_worker  # the child process solving the windowed BA (None: solved in this process)
    worker_cpu = worker.cpu_seconds if worker is not None else (lambda: 0.0)
    for f in frames:
        t, c, cw = time.perf_counter(), time.process_time(), worker_cpu()
        res = vo.process(f.index, f.left, f.right)
        frame_ms.append((time.perf_counter() - t) * 1e3)
        cpu_ms.append((time.process_time() - c + worker_cpu() - cw) * 1e3)
        for s in STAGES:
            stage_ms[s].append(res.timings.get(s, 0.0))
    vo.close()

    med = float(np.median(frame_ms))
    h, w = frames[0].left.shape
    print(f"vslam front-end on {n} frames of {w}x{h} ({Path(args.sequence).name}), images preloaded "
          f"(loading took {load_ms:.1f} ms/frame, not counted)")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (figures are indicative under load)")
    print("(right ORB + stereo run in a worker thread: 'orb' = left image, 'stereo' = wait for the worker)")
    print(f"{'stage':<10}{'median ms':>10}{'mean ms':>10}")
    for s in STAGES:
        a = np.asarray(stage_ms[s])
        print(f"{s:<10}{np.median(a):>10.1f}{np.mean(a):>10.1f}")
    print(f"{'frame':<10}{med:>10.1f}{np.mean(frame_ms):>10.1f}   ({1000.0 / med:.1f} fps)")
    # CPU time of this process (all its threads) and of the BA child process: what the frame costs, whatever else
    # runs on the machine.
    print(f"{'frame CPU':<10}{np.median(cpu_ms):>10.1f}{np.mean(cpu_ms):>10.1f}   (CPU time of the process and its BA "
          "child, load-independent)")
    print(f"goal {GOAL_MS:.0f} ms: ratio {med / GOAL_MS:.2f}")
    for name, ref in PEERS_MS.items():
        print(f"vs {name} {ref:.0f} ms: ratio {med / ref:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
