#!/usr/bin/env python
"""EKF-SLAM beside the graph pipeline, on the same clips in the same run, and the filter's cost growth with K.

    .venv/bin/python scripts/bench_filter.py [CLIP ...] [--ks 50,100,200,400,800,1600] [--out results/bench_filter]
        [--no-graph-loop] [--sample-ks 50,100,200,400] [--skip-cost]

Per clip (default: the built-in sample, and KITTI raw 0001 and KITTI odometry S2 from ../shared/data when present):
`vslam run` with defaults (graph, loop closure), `--no-loop` (graph, odometry only) and `--estimator ekf` (same
front-end feeding EKF-SLAM, K = filter.max_landmarks), one after the other in this process. Printed per row: APE
SE(3) (translation RMSE, the project's evaluator), frames lost, frame ms (median of frames.csv), the filter's own ms
per frame, NEES share inside the two-sided 95 % chi2(6) interval and below its 95 % quantile, and the EKF/no-loop
APE ratio (issue #19's target: <= 3 on the sample).

Cost growth: one Joseph update of a fixed 25 landmarks (75 rows) on a state of K landmarks (6 + 3K), median of
repeats, for each K of --ks; the exponent of time ~ K^p fitted on the K >= 200 points (the O(K^2) products
dominate there; issue #19's target p in 1.7-2.3). With --sample-ks, also real EKF runs on the sample at those K:
their median ms per Joseph update (rows vary) and per frame. The plot (cost_vs_K.png) and a JSON of every figure go
to --out. One BLAS thread, as `vslam run` uses.
"""

from __future__ import annotations

from vslam.blas_threads import single_threaded_blas  # noqa: E402  (does not load numpy)

single_threaded_blas()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VSLAM_DATA", ROOT.parent / "shared" / "data"))
sys.path.insert(0, str(ROOT))

CLIPS = {
    "sample": (ROOT / "sequences" / "sample", None),
    "raw 0001": (DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync",
                 DATA / "kitti_raw" / "ground_truth" / "2011_09_26_drive_0001_sync.txt"),
    "S2": (DATA / "kitti_odometry" / "sequences" / "S2", None),
}


def run_variant(path: Path, gt: Path | None, out: Path, variant: str, k: int = 300) -> dict:
    """One `vslam run` of `variant` ('graph', 'graph --no-loop', 'ekf') on a clip; its figures."""
    from vslam.config import Config
    from vslam.datasets import open_sequence
    from vslam.ekf_pipeline import run_ekf_pipeline
    from vslam.outputs import ape_rmse, read_frame_log
    from vslam.pipeline import run_pipeline

    seq = open_sequence(path, gt=gt)
    cfg = Config()
    cfg.run.progress = False
    cfg.run.export_map = cfg.run.export_colmap = False
    cfg.filter.max_landmarks = k
    t0 = time.perf_counter()
    if variant == "ekf":
        s = run_ekf_pipeline(seq, out, cfg)
    else:
        cfg.run.loop_closure = variant == "graph"
        s = run_pipeline(seq, out, cfg)
    wall = time.perf_counter() - t0
    frames = read_frame_log(out / "frames.csv")
    row = {"variant": variant, "frames": s.n_frames, "lost": len(s.lost_frames),
           "ape_se3_m": ape_rmse(s.metrics) if s.metrics else None,
           "frame_ms_median": float(np.median(frames["frame_ms"])), "wall_s": wall}
    if variant == "ekf":
        timing = json.loads((out / "timing.json").read_text())
        row["filter_ms_median"] = timing["filter"]["median_ms"]
        row["joseph_update_ms_median"] = timing["filter"]["joseph_update_median_ms"]
        row.update({f"nees_{k2}": v for k2, v in s.filter.get("nees", {}).items()})
        f = np.genfromtxt(out / "filter.csv", delimiter=",", names=True)
        ok = f["nis_dof"] > 0
        from vslam.filter.consistency import share_inside

        nis = share_inside(f["nis"][ok], f["nis_dof"][ok].astype(int))
        row["nis_two_sided"], row["nis_mean_per_dof"] = nis["two_sided"], float(np.mean(f["nis"][ok] / f["nis_dof"][ok]))
    return row


def joseph_cost(ks: list[int], rows_landmarks: int = 25, repeats: int = 7, seed: int = 0) -> list[dict]:
    """Median ms of one Joseph update of `rows_landmarks` stereo landmarks on states of K landmarks."""
    from vslam.filter.joseph import joseph_update

    rng = np.random.default_rng(seed)
    out = []
    for k in ks:
        n = 6 + 3 * k
        B = rng.normal(size=(n, 12)) * 0.1
        P = B @ B.T + 0.01 * np.eye(n)
        slots = rng.choice(k, size=min(rows_landmarks, k), replace=False)
        cols = np.r_[np.arange(6), (6 + 3 * slots[:, None] + np.arange(3)).ravel()]
        r = 3 * len(slots)
        H = rng.normal(size=(r, len(cols)))
        R = np.eye(r)
        nu = rng.normal(size=r)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            joseph_update(P, cols, H, R, nu)
            times.append((time.perf_counter() - t0) * 1e3)
        out.append({"K": k, "state_dim": n, "rows": r, "ms_median": float(np.median(times)),
                    "ms_min": float(np.min(times))})
    return out


def fit_exponent(ks: np.ndarray, ms: np.ndarray, k_min: int = 200) -> float:
    """Slope p of log(ms) = p log(K) + c over the points with K >= k_min."""
    sel = ks >= k_min
    return float(np.polyfit(np.log(ks[sel]), np.log(ms[sel]), 1)[0])


def plot_cost(cost: list[dict], exponent: float, sample_rows: list[dict], path: Path) -> None:
    """cost_vs_K.png: ms per Joseph update against K (log-log) with the K^2 guide, and the real runs' figures."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    ks = np.array([c["K"] for c in cost], float)
    ms = np.array([c["ms_min"] for c in cost])
    fig, ax = plt.subplots(figsize=(6.0, 4.2))
    ax.loglog(ks, ms, "o-", label=f"one update, 75 rows (fit K^{exponent:.2f}, K >= 200)")
    ref = ms[-1] * (ks / ks[-1]) ** 2
    ax.loglog(ks, ref, ":", color="0.5", label="K^2")
    if sample_rows:
        kk = np.array([r["K"] for r in sample_rows], float)
        ax.loglog(kk, [r["joseph_update_ms_median"] for r in sample_rows], "s--",
                  label="vslam run --estimator ekf, sample: ms per update")
        ax.loglog(kk, [r["filter_ms_median"] for r in sample_rows], "^--", label="... filter ms per frame")
    ax.set_xlabel("K (landmarks in the state)")
    ax.set_ylabel("ms")
    ax.set_title("EKF-SLAM cost against the number of landmarks")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> int:
    """Run the comparison and the cost measurement; print the tables; write the JSON and the plot."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clips", nargs="*", help="clip names (sample, 'raw 0001', S2) or sequence folders")
    ap.add_argument("--ks", default="50,100,200,400,800,1600", help="K values of the cost measurement")
    ap.add_argument("--sample-ks", default="", help="K values of real EKF runs on the sample (e.g. 50,100,200,400)")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_filter"))
    ap.add_argument("--no-graph-loop", action="store_true", help="skip the graph run with loop closure")
    ap.add_argument("--skip-cost", action="store_true", help="skip the cost-vs-K measurement")
    args = ap.parse_args()
    from vslam.errors import VslamError

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.clips or list(CLIPS)
    started = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    print(f"bench_filter {started}, load {os.getloadavg()[0]:.1f}")
    rows = []
    variants = ["graph --no-loop", "ekf"] if args.no_graph_loop else ["graph", "graph --no-loop", "ekf"]
    for name in names:
        path, gt = CLIPS.get(name, (Path(name), None))
        if not Path(path).exists():
            print(f"{name}: {path} not found, skipped")
            continue
        for v in variants:
            try:
                r = run_variant(path, gt, out / name.replace(" ", "_") / v.replace(" --", "_").replace(" ", "_"), v)
            except VslamError as exc:
                print(f"{name} {v}: {exc}")
                continue
            r["clip"] = name
            rows.append(r)
            print(f"  {name:10s} {v:16s} APE {r['ape_se3_m'] if r['ape_se3_m'] is not None else float('nan'):.4f} m"
                  f"  lost {r['lost']}  frame {r['frame_ms_median']:.1f} ms"
                  + (f"  filter {r['filter_ms_median']:.1f} ms  NEES in 95 % {100 * r.get('nees_two_sided', np.nan):.0f} %"
                     f" (below upper {100 * r.get('nees_below_upper', np.nan):.0f} %, mean {r.get('nees_mean', np.nan):.2f})"
                     f"  NIS in 95 % {100 * r['nis_two_sided']:.0f} % (NIS/dof {r['nis_mean_per_dof']:.2f})"
                     if v == "ekf" else ""), flush=True)
    print("\n| clip | variant | frames | lost | APE SE(3) m | frame ms (median) | filter ms/frame | NEES in 95 % | NEES < 95 % quantile | NIS in 95 % |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        e = r["variant"] == "ekf"
        print(f"| {r['clip']} | {r['variant']} | {r['frames']} | {r['lost']} | "
              f"{r['ape_se3_m']:.4f} | {r['frame_ms_median']:.1f} | " if r["ape_se3_m"] is not None else
              f"| {r['clip']} | {r['variant']} | {r['frames']} | {r['lost']} | – | {r['frame_ms_median']:.1f} | ", end="")
        print(f"{r['filter_ms_median']:.1f} | {100 * r.get('nees_two_sided', np.nan):.0f} % | "
              f"{100 * r.get('nees_below_upper', np.nan):.0f} % | {100 * r['nis_two_sided']:.0f} % |" if e else "– | – | – | – |")
    for name in names:
        by = {r["variant"]: r for r in rows if r["clip"] == name}
        if "ekf" in by and "graph --no-loop" in by and by["ekf"]["ape_se3_m"] and by["graph --no-loop"]["ape_se3_m"]:
            ratio = by["ekf"]["ape_se3_m"] / by["graph --no-loop"]["ape_se3_m"]
            print(f"{name}: EKF APE / graph --no-loop APE = {ratio:.2f}" + (" (target <= 3: met)" if ratio <= 3 else
                                                                              " (target <= 3: not met)"))
    result = {"started": started, "rows": rows}
    if not args.skip_cost:
        ks = [int(k) for k in args.ks.split(",")]
        cost = joseph_cost(ks)
        arr_k = np.array([c["K"] for c in cost], float)
        p = fit_exponent(arr_k, np.array([c["ms_min"] for c in cost]))
        print("\ncost of one Joseph update (25 landmarks, 75 rows):")
        for c in cost:
            print(f"  K {c['K']:5d}  state {c['state_dim']:5d}  {c['ms_median']:8.2f} ms (min {c['ms_min']:.2f})")
        print(f"fitted exponent (K >= 200): {p:.2f}  (target 1.7-2.3: {'met' if 1.7 <= p <= 2.3 else 'not met'})")
        mins = np.array([c["ms_min"] for c in cost])
        slopes = np.diff(np.log(mins)) / np.diff(np.log(arr_k))
        print("  slope between consecutive K: " + ", ".join(f"{int(a)}-{int(b)}: {s:.2f}" for a, b, s in
                                                            zip(arr_k[:-1], arr_k[1:], slopes)))
        sample_rows = []
        for k in [int(k) for k in args.sample_ks.split(",") if k]:
            r = run_variant(CLIPS["sample"][0], None, out / f"sample_K{k}", "ekf", k)
            r["K"] = k
            sample_rows.append(r)
            print(f"  sample K {k:4d}: APE {r['ape_se3_m']:.4f} m, {r['joseph_update_ms_median']:.2f} ms per update, "
                  f"filter {r['filter_ms_median']:.1f} ms per frame, NEES in 95 % {100 * r.get('nees_two_sided', np.nan):.0f} %",
                  flush=True)
        plot_cost(cost, p, sample_rows, out / "cost_vs_K.png")
        print(f"plot: {out / 'cost_vs_K.png'}")
        result.update(cost=cost, exponent=p, sample_k=sample_rows)
    (out / "bench_filter.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"figures: {out / 'bench_filter.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
