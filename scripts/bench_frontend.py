#!/usr/bin/env python
"""Front-end speed beside the peers, measured in the same run on the same frames: median ms per frame of vslam,
LIBVISO2 and ORB-SLAM3 in interleaved rounds, and vslam's ratio to each peer taken within each round.

    .venv/bin/python scripts/bench_frontend.py [SEQUENCE] [--frames N] [--rounds 3] [--no-peers] [--config FILE]
    .venv/bin/python scripts/bench_frontend.py SEQUENCE --vslam-only [--json]    # one vslam measurement only

SEQUENCE is any clip vslam reads (default KITTI raw 2011_09_26 drive 0001 from ../shared/data, with its ground
truth). Its first N frames (default 108) are written as a KITTI-odometry view (`clip_views.write_view`: symlinks
where possible), the only layout the peers read, and every system runs on that view. Each round runs LIBVISO2, then
ORB-SLAM3, then vslam, each in its own process (`../shared/peers/run.sh` for the peers, this script in
`--vslam-only --json` mode for vslam); the ratio vslam/peer is computed within a round, so a machine that is slower
for a while (other processes, a 2x spread between machines of one kind) slows both sides of it alike. Reported: per
round each system's median ms/frame, the medians over rounds, the ratios as median and min-max over rounds, the peers'
APE (SE(3) alignment, translation RMSE, with vslam's evaluator), vslam's stage table of its median round and its CPU
per frame, and a Markdown table for the README's speed section.

What is timed, images decoded into memory before the clock starts in every case:
- LIBVISO2: `VisualOdometryStereo::process()` per frame (frame-to-frame stereo VO, one thread).
- ORB-SLAM3: `TrackStereo` per frame (the tracking call), with its local mapping and loop closing running in their
  own threads meanwhile (their work is not in the figure unless tracking waits for it).
- vslam: the whole front-end frame, `StereoOdometry.process`, with the windowed BA of the previous keyframe solved
  in its child process meanwhile ("ba" is the wait for it plus applying it); one BLAS thread, as `vslam run` sets.
  Its CPU per frame adds this process's CPU time (all threads) and the BA child's.

Stages overlap: the right image's ORB and the stereo matching run in a worker thread while the main thread extracts
the left image and tracks the map, so "orb" is the left extraction and "stereo" the wait for the worker; the stage
medians do not add up to the frame median. A peer that cannot be built or run is skipped with the reason printed;
vslam is measured regardless. Figures move with the machine's load (printed with them); the ratios much less.
"""

from __future__ import annotations

import os

# The peers get the environment as it was; vslam gets one BLAS thread, as `vslam run` does (must be set before numpy
# loads): BLAS worker threads only spin on the front-end's small products.
_ENV_AT_START = dict(os.environ)

from vslam.blas_threads import single_threaded_blas  # noqa: E402  (does not load numpy)

single_threaded_blas()

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views  # noqa: E402
import peers  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SEQ = clip_views.RAW_0001
DEFAULT_FRAMES = 108
GOAL_MS = 40.0
VSLAM = "vslam"
VSLAM_RUN = "vslam-run"  # `vslam run` end to end on the same view: PNG decoding, loop closing, exports
END_TO_END_GOAL = 1.15  # issue: `vslam run` within 1.15x of the front-end figure


def measure_vslam(sequence: str, n_frames: int, config: str | None) -> dict:
    """Time StereoOdometry.process on the first n_frames of `sequence`, images preloaded: per-stage, per-frame wall
    (ms) and CPU (ms, this process and the BA child) statistics as a JSON-ready dict."""
    from vslam.config import load_config
    from vslam.datasets import open_sequence
    from vslam.odometry import STAGES, StereoOdometry

    seq = open_sequence(sequence)
    n = min(n_frames, len(seq))
    t0 = time.perf_counter()
    frames = [seq[i] for i in range(n)]
    load_ms = (time.perf_counter() - t0) * 1e3 / max(n, 1)
    cfg = load_config(config)
    vo = StereoOdometry(seq.camera, cfg.frontend)
    frame_ms, cpu_ms, stage_ms = [], [], {s: [] for s in STAGES}
    worker = vo.bundle_worker  # the child process solving the windowed BA (None: solved in this process)
    worker_cpu = worker.cpu_seconds if worker is not None else (lambda: 0.0)
    load_avg = os.getloadavg()[0]
    # As `vslam run` does: each pair's features start in the tracker's workers one frame ahead (there the loader
    # starts them once the pair is decoded), so the next pair's extraction runs while this one is tracked; it is
    # started inside the timed frame, and the per-frame figure is the steady-state time between frames.
    pending = vo.extract_ahead(frames[0].left, frames[0].right) if frames else None
    t_all = time.perf_counter()
    for k, f in enumerate(frames):
        t, c, cw = time.perf_counter(), time.process_time(), worker_cpu()
        ahead = vo.extract_ahead(frames[k + 1].left, frames[k + 1].right) if k + 1 < n else None
        res = vo.process(f.index, f.left, f.right, pending)
        pending = ahead
        frame_ms.append((time.perf_counter() - t) * 1e3)
        cpu_ms.append((time.process_time() - c + worker_cpu() - cw) * 1e3)
        for s in STAGES:
            stage_ms[s].append(res.timings.get(s, 0.0))
    total_ms = (time.perf_counter() - t_all) * 1e3 / max(n, 1)
    vo.close()
    h, w = frames[0].left.shape
    return {
        "system": VSLAM,
        "sequence": str(sequence),
        "frames": n,
        "width": int(w),
        "height": int(h),
        "load_ms_per_frame": load_ms,
        "ba_in_child_process": worker is not None,
        "stages": {s: {"median_ms": float(np.median(stage_ms[s])), "mean_ms": float(np.mean(stage_ms[s]))}
                   for s in STAGES},
        "median_ms": float(np.median(frame_ms)),
        "mean_ms": float(np.mean(frame_ms)),
        "total_ms_per_frame": total_ms,  # the whole loop's wall time / frames (equals mean_ms up to the loop's own)
        "cpu_median_ms": float(np.median(cpu_ms)),
        "cpu_mean_ms": float(np.mean(cpu_ms)),
        "load_average": load_avg,
    }


def print_stage_table(d: dict) -> None:
    """vslam's stage medians and means, the frame and its CPU time, from a measure_vslam dict."""
    print("(right ORB + stereo run in a worker thread: 'orb' = left image, 'stereo' = wait for the worker; "
          "'ba' = wait for the BA child + applying it)")
    print(f"{'stage':<10}{'median ms':>10}{'mean ms':>10}")
    for s, v in d["stages"].items():
        print(f"{s:<10}{v['median_ms']:>10.1f}{v['mean_ms']:>10.1f}")
    print(f"{'frame':<10}{d['median_ms']:>10.1f}{d['mean_ms']:>10.1f}   ({1000.0 / d['median_ms']:.1f} fps)")
    # CPU time of the process (all its threads) and of the BA child: what the frame costs, whatever else runs.
    print(f"{'frame CPU':<10}{d['cpu_median_ms']:>10.1f}{d['cpu_mean_ms']:>10.1f}   (CPU time of the process and its "
          "BA child)")


def run_vslam_process(seq_dir: Path, n: int, config: str | None) -> dict:
    """One vslam measurement in a fresh process (this script, --vslam-only --json); its dict."""
    cmd = [sys.executable, str(Path(__file__).resolve()), str(seq_dir), "--vslam-only", "--json", "--frames", str(n)]
    if config:
        cmd += ["--config", config]
    r = subprocess.run(cmd, capture_output=True, text=True)
    lines = [ln for ln in r.stdout.strip().splitlines() if ln.strip()]
    if r.returncode != 0 or not lines:
        tail = "\n".join(r.stderr.strip().splitlines()[-10:])
        raise SystemExit(f"vslam measurement failed (exit {r.returncode}): {' '.join(cmd)}\n{tail}")
    return json.loads(lines[-1])


def run_vslam_end_to_end(view: Path, n: int, config: str | None, out: Path) -> dict:
    """`vslam run VIEW -o OUT` with defaults (loop closing, exports, images decoded as they come) in its own process:
    median ms/frame from its frames.csv (each frame from its start to its poses written, waits for decoding
    included), and the process's whole wall time per frame (start-up, finish and exports included)."""
    from vslam.outputs import read_frame_log

    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "vslam", "run", str(view), "-o", str(out), "--no-progress"]
    if config:
        cmd += ["--config", config]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        tail = "\n".join(r.stderr.strip().splitlines()[-5:])
        return {"error": f"vslam run exited {r.returncode}: {tail}"}
    frames = read_frame_log(out / "frames.csv")
    k = len(frames["frame_ms"])
    return {"system": VSLAM_RUN, "frames": k, "median_ms": float(np.median(frames["frame_ms"])),
            "mean_ms": float(np.mean(frames["frame_ms"])), "wall_ms_per_frame": wall * 1e3 / max(k, 1)}


def git_head() -> str:
    """Short HEAD commit of the project, marked when vslam/ differs from it (the code measured)."""
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "vslam"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (" + uncommitted vslam/ changes" if dirty else "")


def middle_index(values: list[float]) -> int:
    """Index of the median element (the lower middle one for an even count)."""
    order = np.argsort(values, kind="stable")
    return int(order[(len(values) - 1) // 2])


def spread(values: list[float]) -> str:
    """'median (min-max)' of values, 2 decimals."""
    return f"{np.median(values):.2f} ({min(values):.2f}-{max(values):.2f})"


def ms_spread(values: list[float]) -> str:
    """'median (min-max)' of ms values, 1 decimal."""
    return f"{np.median(values):.1f} ({min(values):.1f}-{max(values):.1f})"


def run_rounds(view: Path, n: int, rounds: int, systems: list[str], config: str | None, work: Path) -> list[dict]:
    """Interleaved rounds: each system once per round, in `systems` order; per round {system: result dict or an
    'error' dict}; prints each measurement as it ends."""
    out = []
    for r in range(rounds):
        res: dict[str, dict] = {}
        for name in systems:
            load = os.getloadavg()[0]
            if name == VSLAM:
                d = run_vslam_process(view, n, config)
            elif name == VSLAM_RUN:
                d = run_vslam_end_to_end(view, n, config, work / f"vslam_run_round{r + 1}")
            else:
                try:
                    d = peers.run_peer(name, view, work / f"{name}_round{r + 1}", env=_ENV_AT_START)
                except (peers.PeerError, OSError) as e:
                    d = {"error": str(e)}
                else:
                    try:  # a pose file that cannot be evaluated loses its APE, not its timing
                        d["ape"] = peers.evaluate_peer(d, view)
                    except Exception as e:  # noqa: BLE001
                        print(f"  round {r + 1}: {peers.LABELS[name]} poses not evaluated: {e}", flush=True)
            d["load_before"] = load
            res[name] = d
            label = peers.LABELS.get(name, name)
            if "error" in d:
                print(f"  round {r + 1}: {label:<9} FAILED: {d['error']}", flush=True)
            else:
                ape = d.get("ape")
                extra = f", APE {ape['ape_rmse_m']:.3f} m" if ape else ""
                extra += f", CPU {d['cpu_median_ms']:.1f} ms" if name == VSLAM else ""
                extra += f", whole run {d['wall_ms_per_frame']:.1f} ms/frame" if name == VSLAM_RUN else ""
                print(f"  round {r + 1}: {label:<9} {d['median_ms']:7.1f} ms/frame median (load {load:.2f}{extra})",
                      flush=True)
        out.append(res)
    return out


def summarise(results: list[dict], systems: list[str], peer_names: list[str]) -> dict:
    """Per system the per-round medians (None where a round failed), per peer the within-round ratios, and the
    median round of vslam."""
    ms = {s: [r[s].get("median_ms") for r in results] for s in systems}
    ratios = {p: [r[VSLAM]["median_ms"] / r[p]["median_ms"] for r in results if "median_ms" in r[p]]
              for p in peer_names}
    apes = {p: [r[p]["ape"]["ape_rmse_m"] for r in results if r[p].get("ape")] for p in peer_names}
    mid = middle_index(ms[VSLAM])
    e2e = [(r[VSLAM_RUN]["median_ms"] / r[VSLAM]["median_ms"], r[VSLAM_RUN]["wall_ms_per_frame"] / r[VSLAM]["median_ms"])
           for r in results if "median_ms" in r.get(VSLAM_RUN, {})]
    return {"ms": ms, "ratios": ratios, "apes": apes, "median_round": mid, "end_to_end": e2e}


def print_report(results: list[dict], systems: list[str], peer_names: list[str], s: dict) -> None:
    """The round table, the medians over rounds and the ratios."""
    labels = [peers.LABELS.get(x, x) for x in systems]
    head = f"{'round':<8}" + "".join(f"{lb:>11}" for lb in labels)
    head += "".join(f"{'vslam/' + peers.LABELS[p]:>17}" for p in peer_names) + f"{'load':>7}"
    print("\nmedian ms per frame")
    print(head)
    for i, r in enumerate(results):
        row = f"{i + 1:<8}" + "".join(f"{r[x]['median_ms']:>11.1f}" if "median_ms" in r[x] else f"{'failed':>11}"
                                      for x in systems)
        for p in peer_names:
            row += (f"{r[VSLAM]['median_ms'] / r[p]['median_ms']:>17.2f}" if "median_ms" in r[p] else f"{'-':>17}")
        row += f"{r[systems[0]]['load_before']:>7.2f}"
        print(row)
    row = f"{'median':<8}"
    for x in systems:
        v = [m for m in s["ms"][x] if m is not None]
        row += f"{np.median(v):>11.1f}" if v else f"{'-':>11}"
    for p in peer_names:
        row += f"{np.median(s['ratios'][p]):>17.2f}" if s["ratios"][p] else f"{'-':>17}"
    print(row)
    print()
    for p in peer_names:
        if s["ratios"][p]:
            print(f"vslam / {peers.LABELS[p]}: {spread(s['ratios'][p])}   (median (min-max) of the "
                  f"{len(s['ratios'][p])} per-round ratios)")
    if s["end_to_end"]:
        per_frame, whole = zip(*s["end_to_end"])
        print(f"vslam run / vslam front-end: {spread(list(per_frame))} per frame (frames.csv median), "
              f"{spread(list(whole))} whole run (wall incl. start-up and exports / frames); goal "
              f"<= {END_TO_END_GOAL}")
    for p in peer_names:
        if s["apes"][p]:
            a = s["apes"][p]
            print(f"{peers.LABELS[p]} APE SE(3) translation RMSE: {np.median(a):.3f} m "
                  f"({min(a):.3f}-{max(a):.3f} over rounds)")


def markdown_block(results: list[dict], systems: list[str], peer_names: list[str], s: dict, meta: dict) -> str:
    """One Markdown table (a row per system) for the README's speed section."""
    v = results[s["median_round"]][VSLAM]
    cpu = [r[VSLAM]["cpu_median_ms"] for r in results]
    loads = [r[x]["load_before"] for r in results for x in systems]
    stages = ", ".join(f"{k} {d['median_ms']:.1f}" for k, d in v["stages"].items())
    title = (f"same run, {meta['frames']} frames of {meta['clip']} ({v['width']}x{v['height']}), {len(results)} "
             f"interleaved rounds, {meta['date']}, HEAD {meta['head']}, load {min(loads):.1f}-{max(loads):.1f}")
    lines = [
        f"| {title} | what is timed | median ms/frame: median of rounds (min-max) | vslam / system: median "
        "(min-max) of per-round ratios | APE SE(3) |",
        "|---|---|---|---|---|",
    ]
    for p in peer_names:
        m = [x for x in s["ms"][p] if x is not None]
        if not m:
            continue
        a = s["apes"][p]
        ape = f"{np.median(a):.3f} m" + (f" ({min(a):.3f}-{max(a):.3f})" if len(a) > 1 else "") if a else "–"
        few = f"; {len(m)} of {len(results)} rounds ran" if len(m) < len(results) else ""
        lines.append(f"| {peers.LABELS[p]} | {peers.TIMED[p]}{few} | {ms_spread(m)} | {spread(s['ratios'][p])} | "
                     f"{ape} |")
    run_ms = [x for x in s["ms"].get(VSLAM_RUN, []) if x is not None]
    if run_ms:
        per_frame, whole = zip(*s["end_to_end"])
        lines.append(f"| vslam run | `vslam run` end to end: PNG decoding, loop closing, outputs (frames.csv median); "
                     f"whole run / front-end {spread(list(whole))} | {ms_spread(run_ms)} | vslam run / front-end: "
                     f"{spread(list(per_frame))} | – |")
    lines.append(
        f"| **vslam** | whole front-end frame, BA in its child process; median round's stages (median ms): {stages}; "
        f"CPU {ms_spread(cpu)} ms/frame incl. BA child | **{ms_spread(s['ms'][VSLAM])}** | – | – |"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("sequence", nargs="?", default=str(DEFAULT_SEQ), help="stereo clip folder (default KITTI raw 0001)")
    ap.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help=f"first N frames (default {DEFAULT_FRAMES})")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--no-peers", action="store_true", help="measure vslam only (still in rounds, own processes)")
    ap.add_argument("--config", default=None, help="YAML config overriding vslam's defaults")
    ap.add_argument("--no-end-to-end", action="store_true",
                    help="skip the `vslam run` end-to-end measurement in each round")
    ap.add_argument("--gt", default=None, help="ground-truth pose file of the clip (for the peers' APE) when "
                    "not found with it (default: drive 0001's for the default clip)")
    ap.add_argument("--work", default=None, help="folder for the view and the peers' outputs (kept); default a "
                    "temporary folder, removed at the end")
    ap.add_argument("--vslam-only", action="store_true", help="one vslam measurement on SEQUENCE in this process")
    ap.add_argument("--json", action="store_true", help="with --vslam-only: print the result as one JSON line")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.rounds < 1:
        ap.error("--frames and --rounds must be at least 1")

    if args.vslam_only:
        d = measure_vslam(args.sequence, args.frames, args.config)
        if args.json:
            print(json.dumps(d))
        else:
            print(f"vslam front-end on {d['frames']} frames of {d['width']}x{d['height']} ({Path(args.sequence).name}),"
                  f" images preloaded (loading took {d['load_ms_per_frame']:.1f} ms/frame, not counted)")
            print(f"machine: {os.cpu_count()} cores, load average {d['load_average']:.2f}")
            print_stage_table(d)
        return 0

    gt = args.gt
    if gt is None and Path(args.sequence).resolve() == DEFAULT_SEQ.resolve():
        gt = clip_views.RAW_0001_GT if clip_views.RAW_0001_GT.is_file() else None
    clip = clip_views.open_clip(args.sequence, gt)
    n = min(args.frames, len(clip))
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_frontend_"))
    try:
        view = clip_views.write_view(clip, work / "view", np.arange(n))
        peer_names = []
        if not args.no_peers:
            for p in peers.PEERS:
                why = peers.peer_unavailable(p, _ENV_AT_START)
                if why:
                    print(f"{peers.LABELS[p]} skipped: {why}")
                else:
                    peer_names.append(p)
        systems = peer_names + [VSLAM] + ([] if args.no_end_to_end else [VSLAM_RUN])
        meta = {"frames": n, "clip": Path(args.sequence).name, "head": git_head(),
                "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
        print(f"{n} frames of {args.sequence} as a KITTI-odometry view ({view}); {args.rounds} rounds of "
              f"{', '.join(peers.LABELS.get(x, x) for x in systems)}, each in its own process")
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; HEAD {meta['head']}; "
              f"{meta['date']}", flush=True)
        results = run_rounds(view, n, args.rounds, systems, args.config, work)
        # A peer that failed in every round is dropped from the summary (its reason was printed).
        peer_names = [p for p in peer_names if any("median_ms" in r[p] for r in results)]
        systems = peer_names + [VSLAM] + ([] if args.no_end_to_end else [VSLAM_RUN])
        s = summarise(results, systems, peer_names)
        print_report(results, systems, peer_names, s)
        mid = results[s["median_round"]][VSLAM]
        cpu = [r[VSLAM]["cpu_median_ms"] for r in results]
        print(f"\nvslam stages, median round ({s['median_round'] + 1}; {mid['width']}x{mid['height']}, images "
              f"preloaded, loading {mid['load_ms_per_frame']:.1f} ms/frame not counted)")
        print_stage_table(mid)
        print(f"frame CPU median over rounds: {ms_spread(cpu)} ms (process + BA child)")
        print(f"goal {GOAL_MS:.0f} ms: ratio {np.median(s['ms'][VSLAM]) / GOAL_MS:.2f} (absolute, this machine now)")
        print(f"load average now {' / '.join(f'{x:.2f}' for x in os.getloadavg())} (1 / 5 / 15 min)")
        head_now = git_head()
        if head_now != meta["head"]:
            # Others commit while this runs: each vslam round ran the code on disk when it started.
            print(f"HEAD changed during the run: {meta['head']} at the start, {head_now} at the end")
            meta["head"] = f"{meta['head']} (at start; {head_now} at end)"
        print("\nMarkdown for the README's speed section:\n")
        print(markdown_block(results, systems, peer_names, s, meta))
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
