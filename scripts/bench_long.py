#!/usr/bin/env python
"""Long runs: a clip driven forward and back LAPS times (symlinks, no copies), `vslam run` with defaults on it, and
per lap (one forward and one backward pass) the cost per frame, loop closing per keyframe, keyframes added,
resident memory and APE.

    .venv/bin/python scripts/bench_long.py [CLIP] [--gt FILE] [--laps 10] [--work DIR] [--config FILE] [--peers]
    .venv/bin/python scripts/bench_long.py sequences/sample --circuit --laps 3     # laps of a closed circuit

After the first forward pass every frame revisits a mapped place, so a SLAM system whose cost grows with the area
(not with time) keeps lap 10 as cheap as lap 1 and adds no keyframes after lap 1. With --peers, LIBVISO2 and
ORB-SLAM3 (../shared/peers/run.sh) run on the same frames in the same run, before vslam, and their per-lap
medians and the ratios vslam/peer are printed beside. Writes WORK/run/ (what `vslam run` writes, including
frames.csv and long_run.png: ms/frame and RSS against the frame index, also embedded in the run's report.html
when the clip has ground truth) and WORK/long_run.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def lap_bounds(n_clip: int, laps: int) -> list[tuple[int, int]]:
    """[start, end) view-frame ranges of each lap (a forward and a backward pass) of
    forward_backward_laps(n_clip, 2 * laps)."""
    bounds, start = [], 0
    for lap in range(laps):
        length = 2 * n_clip - 1 if lap == 0 else 2 * (n_clip - 1)
        bounds.append((start, start + length))
        start += length
    return bounds


def lap_ape(gt: np.ndarray, est: np.ndarray, sl: slice) -> float:
    """APE translation RMSE (m) of the frames `sl`, with one SE(3) alignment of the whole run (gt, est (N, 4, 4))."""
    from vslam.evaluation.alignment import umeyama

    R, t, _ = umeyama(est[:, :3, 3], gt[:, :3, 3])
    p = est[:, :3, 3] @ R.T + t
    err = np.linalg.norm(p[sl] - gt[sl, :3, 3], axis=1)
    return float(np.sqrt(np.mean(err**2)))


def run_vslam(view: Path, out: Path, config: str | None) -> float:
    """`vslam run VIEW -o OUT` with defaults (or --config); returns its wall time in s."""
    cmd = [str(ROOT / ".venv" / "bin" / "vslam"), "run", str(view), "-o", str(out), "--overwrite"]
    if config:
        cmd += ["--config", config]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


def plot_long_run(frames: dict[str, np.ndarray], bounds: list[tuple[int, int]], path: Path) -> Path:
    """long_run.png: ms per frame and resident memory against the frame index, lap boundaries marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    ax[0].plot(frames["frame"], frames["frame_ms"], lw=0.5, color="tab:blue")
    ax[0].set_ylabel("ms / frame")
    ax[0].set_yscale("log")
    ax[1].plot(frames["frame"], frames["rss_mb"], color="tab:red")
    ax[1].set_ylabel("RSS (MB)")
    ax[1].set_xlabel("frame")
    for a in ax:
        for s, _ in bounds[1:]:
            a.axvline(s, color="grey", lw=0.5, ls=":")
    fig.suptitle("vslam run: cost per frame and memory over a long run (dotted: lap boundaries)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def peer_lap_medians(name: str, view: Path, prefix: Path, bounds: list[tuple[int, int]]) -> list[float] | None:
    """Median ms per lap of a peer run on the view (None with a printed reason when it cannot run)."""
    try:
        import peers
    except ImportError as exc:
        print(f"peer {name}: skipped ({exc})")
        return None
    reason = peers.peer_unavailable(name)
    if reason:
        print(f"peer {name}: skipped ({reason})")
        return None
    try:
        peers.run_peer(name, view, prefix)
    except Exception as exc:  # a peer failing must not stop the benchmark of vslam
        print(f"peer {name}: skipped ({exc})")
        return None
    ms = np.loadtxt(f"{prefix}.ms", ndmin=1)
    return [float(np.median(ms[a:b])) for a, b in bounds]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clip", nargs="?", default=str(clip_views.RAW_0001), help="stereo clip (default KITTI raw 0001)")
    ap.add_argument("--gt", default=None, help="ground truth of the clip (default: raw 0001's OXTS file)")
    ap.add_argument("--laps", type=int, default=10, help="laps: forward and back over the clip (default 10)")
    ap.add_argument("--work", default="/tmp/vslam-long", help="folder for the view and the run (default /tmp/vslam-long)")
    ap.add_argument("--config", default=None, help="YAML config for vslam run")
    ap.add_argument("--peers", action="store_true", help="also run LIBVISO2 and ORB-SLAM3 on the same frames")
    ap.add_argument("--circuit", action="store_true",
                    help="the clip is a closed circuit (e.g. the built-in sample): a lap is one forward pass, so "
                         "drift makes every lap after the first a loop closure")
    args = ap.parse_args(argv)

    reason = clip_views.shared_data_missing()
    if reason and args.clip == str(clip_views.RAW_0001):
        print(f"bench_long: {reason}")
        return 2
    gt = args.gt or (str(clip_views.RAW_0001_GT) if args.clip == str(clip_views.RAW_0001) else None)
    clip = clip_views.open_clip(args.clip, gt)
    if args.circuit:
        frames_idx = np.tile(np.arange(len(clip)), args.laps)
        bounds = [(k * len(clip), (k + 1) * len(clip)) for k in range(args.laps)]
    else:
        frames_idx = clip_views.forward_backward_laps(len(clip), 2 * args.laps)
        bounds = lap_bounds(len(clip), args.laps)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    view = clip_views.write_view(clip, work / "view", frames_idx)
    print(f"{args.laps} laps of {Path(args.clip).name} ({len(clip)} frames): {len(frames_idx)} frames -> {view}")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")

    peer_ms: dict[str, list[float]] = {}
    if args.peers:
        for name in ("libviso2", "orbslam3"):
            m = peer_lap_medians(name, view, work / f"peer_{name}", bounds)
            if m is not None:
                peer_ms[name] = m
    out = work / "run"
    wall = run_vslam(view, out, args.config)

    from vslam.outputs import read_frame_log
    from vslam.trajectory.io import read_kitti

    fr = read_frame_log(out / "frames.csv")
    summary = json.loads((out / "summary.json").read_text())
    timing = json.loads((out / "timing.json").read_text())
    est = read_kitti(out / "trajectory.kitti.txt").poses
    gt_file = view.parent.parent / "poses" / "00.txt"
    gt_poses = read_kitti(gt_file).poses if gt_file.is_file() else None

    header = ["lap", "frames", "ms/frame median", "loop ms/keyframe (mean)", "keyframes added", "RSS end (MB)",
              "APE (m)"]
    header += [f"{p} ms" for p in peer_ms] + [f"vslam/{p}" for p in peer_ms]
    rows = []
    for k, (a, b) in enumerate(bounds):
        kf = fr["keyframe"][a:b] > 0
        loop = fr["loop_ms"][a:b][kf]
        ape = lap_ape(gt_poses, est, slice(a, b)) if gt_poses is not None else float("nan")
        med = float(np.median(fr["frame_ms"][a:b]))
        row = [k + 1, b - a, f"{med:.1f}", f"{loop.mean():.1f}" if len(loop) else "–", int(kf.sum()),
               f"{fr['rss_mb'][b - 1]:.0f}", f"{ape:.3f}"]
        row += [f"{peer_ms[p][k]:.1f}" for p in peer_ms] + [f"{med / peer_ms[p][k]:.2f}" for p in peer_ms]
        rows.append(row)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    kf_all = fr["keyframe"] > 0
    med_first = float(np.median(fr["frame_ms"][slice(*bounds[0])]))
    med_last = float(np.median(fr["frame_ms"][slice(*bounds[-1])]))
    added_first = int(kf_all[slice(*bounds[0])].sum())
    added_later = int(kf_all[bounds[0][1]:].sum())
    rss_first, rss_last = fr["rss_mb"][bounds[0][1] - 1], fr["rss_mb"][-1]
    loop_mean = float(fr["loop_ms"][kf_all].mean()) if kf_all.any() else 0.0
    ape = summary.get("ape_se3_rmse_m")
    checks = [
        (f"last lap median {med_last:.1f} ms <= 1.2 x first lap {med_first:.1f} ms", med_last <= 1.2 * med_first),
        (f"loop closing {loop_mean:.1f} ms per keyframe <= 20 ms", loop_mean <= 20.0),
        (f"keyframes added in laps 2-{args.laps} ({added_later}) <= lap 1 ({added_first})", added_later <= added_first),
        (f"RSS after the last lap {rss_last:.0f} MB <= after lap 1 {rss_first:.0f} MB + 100 MB",
         rss_last <= rss_first + 100),
        (f"APE SE(3) of the whole run {ape if ape is None else round(ape, 4)} m <= 0.05 m",
         ape is not None and ape <= 0.05),
    ]
    lines += ["", f"whole run: {len(fr['frame'])} frames in {wall:.0f} s, frame median "
              f"{timing['frame']['median_ms']:.1f} ms, mean {timing['frame']['mean_ms']:.1f} ms; keyframes "
              f"{summary['keyframes']}, loop edges {summary['n_loops']}, pose-graph optimisations "
              f"{timing.get('loop_closing', {}).get('optimizations', 0)}, lost frames {summary['n_lost']}", ""]
    lines += [("met: " if ok else "NOT met: ") + text for text, ok in checks]
    text = "\n".join(lines)
    print(text)
    (work / "long_run.md").write_text(text + "\n")
    plot = plot_long_run(fr, bounds, out / "long_run.png")
    print(f"plot: {plot}")
    report = add_to_report(out, plot, text)
    if report is not None:
        print(f"added to the run report: {report}")
    return 0


def add_to_report(run_dir: Path, plot: Path, table: str) -> Path | None:
    """Append the long-run section (the lap table and the ms/frame + RSS plot, embedded) to the run's report.html
    (written by `vslam run` when the view has ground truth) and link it from report.md; None without a report."""
    import base64
    import html

    page = run_dir / "report.html"
    if not page.is_file():
        return None
    b64 = base64.b64encode(plot.read_bytes()).decode("ascii")
    section = (f"<h2>Long run (scripts/bench_long.py)</h2><pre>{html.escape(table)}</pre>"
               f'<img alt="long_run" src="data:image/png;base64,{b64}">')
    text = page.read_text()
    text = text.replace("</body></html>", section + "</body></html>") if "</body></html>" in text else text + section
    page.write_text(text)
    md = run_dir / "report.md"
    if md.is_file():
        md.write_text(md.read_text() + f"\n## Long run (scripts/bench_long.py)\n\n{table}\n\n![long_run]({plot.name})\n")
    return page


if __name__ == "__main__":
    sys.exit(main())
