#!/usr/bin/env python3
"""Benchmark suite: `vslam run` with defaults on every clip with ground truth and on variants made on the fly.

    python scripts/bench_suite.py [--config FILE] [--rows PATTERN] [--jobs N] [--work DIR] [--out DIR] [--peers]
                                  [--seeds 0 1 2 3]
    python scripts/bench_suite.py --compare OLD.csv NEW.csv

Rows: KITTI raw 2011_09_26 drive 0001, KITTI odometry S2, the EuRoC V1_01 micro clip (static: APE in mm, no path
ratio), the built-in sample, and synthetic clips rendered by scripts/make_sample.py with seeds 1-3 (cached under
the work dir); raw 0001 and S2 also as views made by scripts/clip_views.py (every 2nd / 3rd frame, reversed, first
and second half, brightness x0.6 and x1.4 with seeded noise of 2 grey levels) under WORK/views, never in the
repository. Each row is one `vslam run VIEW -o WORK/runs/ROW` subprocess (log in WORK/runs/ROW/vslam.log); its
metrics come from the run's metrics.json, metrics_sim3.json, summary.json and timing.json, the peers' stored
trajectories (../shared/data/peers) are evaluated by vslam.evaluation, and `--peers` also runs LIBVISO2 and
ORB-SLAM3 (../shared/peers/run.sh) on each real row's view. One table is printed and written as WORK/suite.md and
WORK/suite.csv (or under --out), with summary lines (geometric means of APE SE(3), the worst row per metre of
path, rows failing the issue's targets). `--compare` prints per-row deltas of two CSVs and both summaries: a
change of defaults is kept only if the geometric mean improves and the worst row does not get worse.
With `--seeds`, every row runs once per RANSAC seed (`vslam run --seed S`, runs under WORK/runs/seedS/) and the
table, suite.csv and the summary hold each row's mean over the seeds (per seed: suite_seedS.md / .csv): the seeds
alone move the geometric mean by about 1.5 % and single rows by up to 17 % (README), so a default is judged on the
mean over seeds 0-3.
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views as cv  # noqa: E402
import peers  # noqa: E402

ROOT = cv.ROOT
EUROC = cv.DATA / "euroc" / "V1_01_easy_micro"
EUROC_GT = EUROC / "cam0_groundtruth.tum"
PEER_DATA = cv.DATA / "peers"
PEERS = ("libviso2", "orbslam3")
PEER_TITLES = {"libviso2": "LIBVISO2", "orbslam3": "ORB-SLAM3"}
SYNTH_SEEDS = (1, 2, 3)
NOISE_SIGMA = 2.0
NOISE_SEED = 0

# The issue's targets.
REAL_RATIO_TOL = 0.005
SYNTH_RATIO_TOL = 0.002
SE3_OVER_SIM3_MAX = 2.0
ABS_TARGETS_M = {"raw0001": 0.05, "raw0001/every2": 0.05, "raw0001/every3": 0.05, "s2": 0.43}

CSV_FIELDS = [
    "row", "kind", "static", "frames", "gt_path_m", "ape_se3_m", "ape_sim3_m", "path_ratio", "rpe1_m",
    "kitti_t_pct", "kitti_r_deg_100m", "lost", "keyframes", "loop_edges", "ms_median",
    "libviso2_stored_ape_m", "orbslam3_stored_ape_m",
    "libviso2_ape_m", "libviso2_ms", "orbslam3_ape_m", "orbslam3_ms", "fails", "error",
]
TEXT_FIELDS = {"row", "kind", "static", "fails", "error"}  # the CSV columns that are no figure to average


@dataclass
class Row:
    """One benchmark row: how to make its sequence folder, and what it is compared against."""

    name: str
    kind: str  # "real" | "synthetic"
    prepare: Callable[[], tuple[Path, Path | None]]  # -> (sequence folder for vslam run, --gt file or None)
    peer_view: Callable[[], Path] | None = None  # KITTI-odometry folder of the same frames, for run.sh
    static: bool = False  # path ratio meaningless, APE shown in mm
    stored_peers: dict[str, Path] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------- rows


def _variants(n: int) -> list[tuple[str, np.ndarray, Callable | None, dict | None]]:
    """(suffix, frames, transform, transform key) of the variants of an n-frame clip."""
    all_frames = np.arange(n)
    out: list[tuple[str, np.ndarray, Callable | None, dict | None]] = [
        ("every2", all_frames[::2], None, None),
        ("every3", all_frames[::3], None, None),
        ("reversed", all_frames[::-1], None, None),
        ("first-half", all_frames[: n // 2], None, None),
        ("second-half", all_frames[n // 2:], None, None),
    ]
    for gain in (0.6, 1.4):
        key = {"brightness_noise": [gain, NOISE_SIGMA, NOISE_SEED]}
        out.append((f"gain{gain:g}+noise{NOISE_SIGMA:g}", all_frames,
                    cv.brightness_noise(gain, NOISE_SIGMA, NOISE_SEED), key))
    return out


def _view_maker(clip: Path, gt: Path | None, out: Path, frames: np.ndarray | None, transform, key) -> Callable:
    """A thunk writing (or reusing) a view of the clip; returns its sequence folder."""
    def make() -> Path:
        return cv.write_view_cached(cv.open_clip(clip, gt), out, frames, transform, key)
    return make


def _synth_maker(work: Path, seed: int) -> Callable[[], tuple[Path, Path | None]]:
    """A thunk rendering (or reusing) the synthetic clip of `seed` under WORK/synth/seedN."""
    def make() -> tuple[Path, Path | None]:
        return ensure_synthetic(work / "synth" / f"seed{seed}", seed), None
    return make


def build_rows(work: Path) -> tuple[list[Row], list[str]]:
    """All rows of the suite, and the reasons for clips skipped because they are absent."""
    rows: list[Row] = []
    skipped: list[str] = []
    views = work / "views"
    missing = cv.shared_data_missing()
    real = [("raw0001", cv.RAW_0001, cv.RAW_0001_GT, "kitti_raw_0001"),
            ("s2", cv.S2, None, "kitti_S2")]
    for name, clip, gt, peer_key in real:
        if missing or not clip.is_dir() or (gt is not None and not gt.is_file()):
            skipped.append(f"{name}: {missing or f'{clip if not clip.is_dir() else gt} not found'} (its rows skipped)")
            continue
        stored = {p: PEER_DATA / f"{p}_{peer_key}.kitti.txt" for p in PEERS}
        stored = {p: f for p, f in stored.items() if f.is_file()}
        base_view = (lambda c=clip: c) if gt is None else _view_maker(clip, gt, views / name, None, None, None)
        rows.append(Row(name, "real", lambda c=clip, g=gt: (c, g), base_view, stored_peers=stored))
        n = len(cv.open_clip(clip, gt))
        for suffix, frames, transform, key in _variants(n):
            maker = _view_maker(clip, gt, views / f"{name}_{suffix}", frames, transform, key)
            rows.append(Row(f"{name}/{suffix}", "real", lambda m=maker: (m(), None), maker))
    if missing or not EUROC_GT.is_file():
        skipped.append(f"euroc-micro: {missing or f'{EUROC_GT} not found'} (row skipped)")
    else:
        rows.append(Row("euroc-micro", "real", lambda: (EUROC, EUROC_GT),
                        _view_maker(EUROC, EUROC_GT, views / "euroc-micro", None, None, None), static=True))
    if (cv.SAMPLE / "poses").is_dir():
        rows.append(Row("sample", "synthetic", lambda: (cv.SAMPLE, None)))
    else:
        skipped.append(f"sample: {cv.SAMPLE} has no ground truth (row skipped)")
    for seed in SYNTH_SEEDS:
        rows.append(Row(f"synth-seed{seed}", "synthetic", _synth_maker(work, seed)))
    return rows, skipped


def select_rows(rows: list[Row], pattern: str | None) -> list[Row]:
    """Rows whose name matches any comma-separated pattern (glob when it has *?[, else substring)."""
    if not pattern:
        return rows
    pats = [p.strip() for p in pattern.split(",") if p.strip()]

    def match(name: str) -> bool:
        return any(fnmatch.fnmatchcase(name, p) if any(c in p for c in "*?[") else p in name for p in pats)

    return [r for r in rows if match(r.name)]


def renderer_digest() -> str:
    """SHA-256 of the renderer's source (scripts/make_sample.py and vslam/simulation/*.py)."""
    import hashlib

    h = hashlib.sha256()
    for f in [ROOT / "scripts" / "make_sample.py", *sorted((ROOT / "vslam" / "simulation").glob("*.py"))]:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def ensure_synthetic(out: Path, seed: int) -> Path:
    """The synthetic clip of `seed` (make_sample.py defaults) at `out`, rendered only when generation.json differs
    (or the renderer's source changed since)."""
    ref = json.loads((cv.SAMPLE / "generation.json").read_text()) if (cv.SAMPLE / "generation.json").is_file() else {}
    want = {k: ref[k] for k in ("generator", "frames", "width", "height", "noise_sigma", "supersample", "overlap_m")
            if k in ref}
    want["seed"] = seed
    gen, stamp = out / "generation.json", out / "renderer.sha256"
    digest = renderer_digest()
    if gen.is_file():
        have = json.loads(gen.read_text())
        n_png = len(list((out / "sequences" / "00" / "image_0").glob("*.png")))
        same_code = stamp.is_file() and stamp.read_text().strip() == digest
        if all(have.get(k) == v for k, v in want.items()) and n_png == have.get("frames") and same_code:
            return out
        gen.unlink()  # a stale or interrupted render must not be taken for a finished one
    out.mkdir(parents=True, exist_ok=True)
    log = out / "make_sample.log"
    with open(log, "w") as f:
        rc = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_sample.py"), "-o", str(out),
                             "--seed", str(seed)], stdout=f, stderr=subprocess.STDOUT, cwd=ROOT).returncode
    if rc != 0 or not gen.is_file():
        raise RuntimeError(f"make_sample.py --seed {seed} failed (exit {rc}); see {log}")
    stamp.write_text(digest + "\n")
    return out


# ------------------------------------------------------------------------------------------------- running


def _last_line(path: Path) -> str:
    """The last non-empty line of a text file ('' when absent)."""
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _read_json(path: Path) -> dict | None:
    """A JSON file's content, or None when absent or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def reference_trajectory(seq_dir: Path, gt: Path | None):
    """(ground-truth Trajectory, frame timestamps (N,) s) of a sequence as vslam reads it."""
    seq = cv.open_clip(seq_dir, gt)
    return seq.ground_truth, seq.timestamps()


def evaluate_poses(gt_traj, times: np.ndarray, poses_file: Path) -> tuple[float, float]:
    """(APE SE(3) translation RMSE m, GT path m) of a KITTI pose file with one pose per frame of `times`."""
    from vslam.evaluation import evaluate
    from vslam.trajectory import Trajectory, read_kitti

    est = read_kitti(poses_file)
    if len(est) != len(times):
        raise RuntimeError(f"{poses_file.name} has {len(est)} poses for {len(times)} frames")
    m = evaluate(gt_traj, Trajectory(times, est.poses), align="se3", kitti=False)
    return float(m["ape"]["rmse"]), float(m["path_length_m"]["ground_truth"])


def metrics_from_run(out: Path) -> dict:
    """The row's numbers from a finished run's metrics.json, metrics_sim3.json, summary.json and timing.json."""
    r: dict = {}
    m, m3 = _read_json(out / "metrics.json"), _read_json(out / "metrics_sim3.json")
    s, t = _read_json(out / "summary.json"), _read_json(out / "timing.json")
    if s:
        r["frames"] = s.get("frames")
        r["lost"] = s.get("n_lost", len(s.get("lost_frames", [])))
        r["keyframes"] = s.get("keyframes")
        r["loop_edges"] = s.get("n_loops_accepted", s.get("n_loops"))
        r["ape_se3_m"] = s.get("ape_se3_rmse_m")
        r["ape_sim3_m"] = s.get("ape_sim3_rmse_m")
    if m:
        r["ape_se3_m"] = m["ape"]["rmse"]
        r["rpe1_m"] = m["rpe"]["translation"]["rmse"] if m["rpe"].get("n_pairs") else None
        gt_len = m["path_length_m"]["ground_truth"]
        r["gt_path_m"] = gt_len
        # SE(3) alignment is rigid: the aligned estimate's path is the estimate's own, on the associated poses.
        r["path_ratio"] = m["path_length_m"]["estimate_aligned"] / gt_len if gt_len > 0 else None
        k = m.get("kitti")
        if k and k.get("n_segments"):
            r["kitti_t_pct"] = k["t_err_percent"]
            r["kitti_r_deg_100m"] = k["r_err_deg_per_100m"]
    if m3:
        r["ape_sim3_m"] = m3["ape"]["rmse"]
    if t:
        r["ms_median"] = t.get("frame", {}).get("median_ms")
    return r


class PeerRunner:
    """Runs a peer through scripts/peers.py (../shared/peers/run.sh); a peer that fails its first call is disabled
    for the rest of the suite."""

    def __init__(self) -> None:
        self.disabled: dict[str, str] = {}
        self.tried: set[str] = set()
        self.lock = threading.Lock()

    def run(self, peer: str, seq_dir: Path, prefix: Path) -> tuple[Path | None, float | None, str | None]:
        """(poses file, median ms, None) or (None, None, reason) for one peer on one view."""
        with self.lock:
            if peer in self.disabled:
                return None, None, self.disabled[peer]
            first = peer not in self.tried
            self.tried.add(peer)
            reason = peers.peer_unavailable(peer)
            if reason:
                self.disabled[peer] = reason
                return None, None, reason
        prefix.parent.mkdir(parents=True, exist_ok=True)
        try:
            res = peers.run_peer(peer, seq_dir, prefix)
        except peers.PeerError as exc:
            reason = str(exc).splitlines()[-1]
            if first:
                with self.lock:
                    self.disabled[peer] = reason
            return None, None, reason
        return Path(res["poses"]), float(res["median_ms"]), None


def run_row(row: Row, work: Path, config: Path | None, peers: PeerRunner | None, seed: int | None = None) -> dict:
    """Prepare the row's sequence, run vslam on it (with `--seed seed` when given; the peers when asked); the row's
    result dict."""
    t0 = time.perf_counter()
    res: dict = {"row": row.name, "kind": row.kind, "static": row.static, "notes": []}
    runs = work / "runs" if seed is None else work / "runs" / f"seed{seed}"
    out = runs / row.name.replace("/", "_")
    try:
        seq_dir, gt = row.prepare()
    except Exception as e:  # noqa: BLE001 - a row that cannot be made is reported, the suite goes on
        res["error"] = f"could not prepare: {e}"
        return res
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    cmd = [sys.executable, "-m", "vslam", "run", str(seq_dir), "-o", str(out), "--no-progress"]
    if gt is not None:
        cmd += ["--gt", str(gt)]
    if config is not None:
        cmd += ["--config", str(config)]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    with open(out / "vslam.log", "w") as f:
        f.write(" ".join(cmd) + "\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT).returncode
    res.update(metrics_from_run(out))
    if rc != 0:
        res["error"] = f"vslam run exited {rc}: {_last_line(out / 'vslam.log')[:160]} (log {out / 'vslam.log'})"
    elif res.get("ape_se3_m") is None:
        res["error"] = f"no metrics written (log {out / 'vslam.log'})"
    ref = None
    if row.stored_peers or peers is not None:
        try:
            ref = reference_trajectory(seq_dir, gt)
        except Exception as e:  # noqa: BLE001
            res["notes"].append(f"no reference for peers: {e}")
    if ref is not None and ref[0] is not None:
        for p, f in row.stored_peers.items():
            try:
                res[f"{p}_stored_ape_m"] = evaluate_poses(*ref, f)[0]
            except Exception as e:  # noqa: BLE001
                res["notes"].append(f"stored {p}: {e}")
        if peers is not None and row.kind == "real" and row.peer_view is not None:
            view = row.peer_view()
            for p in PEERS:
                poses, ms, reason = peers.run(p, view, work / "peers" / row.name.replace("/", "_") / p)
                if reason:
                    res["notes"].append(f"{p} skipped: {reason}")
                    continue
                res[f"{p}_ms"] = ms
                try:
                    res[f"{p}_ape_m"] = evaluate_poses(*ref, poses)[0]
                except Exception as e:  # noqa: BLE001
                    res["notes"].append(f"{p}: {e}")
    res["fails"] = ";".join(row_failures(res))
    res["wall_s"] = time.perf_counter() - t0
    return res


# ------------------------------------------------------------------------------------------ targets, summary


def _num(v) -> float | None:
    """A float from a CSV cell or a number (None for empty/absent/NaN)."""
    if v is None or v == "":
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(x) else x


def _is_static(r: dict) -> bool:
    """Whether a row (result dict or CSV row) is a static clip."""
    return str(r.get("static")).lower() in ("true", "1")


def row_failures(r: dict) -> list[str]:
    """The issue's targets a row misses (a result dict or a CSV row)."""
    if r.get("error") or _num(r.get("ape_se3_m")) is None:
        return ["run failed"]
    fails = []
    se3, sim3, ratio = _num(r.get("ape_se3_m")), _num(r.get("ape_sim3_m")), _num(r.get("path_ratio"))
    tol = REAL_RATIO_TOL if r.get("kind") == "real" else SYNTH_RATIO_TOL
    if not _is_static(r) and ratio is not None and abs(ratio - 1) > tol:
        fails.append(f"ratio off>{100 * tol:g}%")
    if r.get("kind") == "real" and sim3 is not None and se3 > SE3_OVER_SIM3_MAX * sim3:
        fails.append("SE3>2xSim3")
    limit = ABS_TARGETS_M.get(r.get("row", ""))
    if limit is not None and se3 > limit:
        fails.append(f"APE>{limit:g}m")
    return fails


def _geomean(values: list[float]) -> float | None:
    """Geometric mean of positive values (None when there are none)."""
    v = [x for x in values if x is not None and x > 0]
    return float(np.exp(np.mean(np.log(v)))) if v else None


def summarize(rows: list[dict]) -> dict:
    """Geometric means of APE SE(3) (all, real, synthetic), the worst row per metre of GT path, failure counts."""
    ok = [r for r in rows if _num(r.get("ape_se3_m")) is not None and not r.get("error")]
    s: dict = {}
    for label, sel in (("all", ok), ("real", [r for r in ok if r.get("kind") == "real"]),
                       ("synthetic", [r for r in ok if r.get("kind") == "synthetic"])):
        s[f"geomean_{label}"] = _geomean([_num(r["ape_se3_m"]) for r in sel])
        s[f"n_{label}"] = len(sel)
    per_m = [(_num(r["ape_se3_m"]) / _num(r["gt_path_m"]), r["row"]) for r in ok
             if not _is_static(r) and (_num(r.get("gt_path_m")) or 0) > 0]
    s["worst"] = max(per_m) if per_m else None
    fails = {r["row"]: row_failures(r) for r in rows}
    real = [r for r in rows if r.get("kind") == "real"]
    synth = [r for r in rows if r.get("kind") == "synthetic"]
    s["fail_counts"] = {
        "run failed": sum("run failed" in fails[r["row"]] for r in rows),
        f"real |ratio-1| > {100 * REAL_RATIO_TOL:g} %": sum(any(f.startswith("ratio") for f in fails[r["row"]])
                                                         for r in real),
        "real APE SE(3) > 2x Sim(3)": sum("SE3>2xSim3" in fails[r["row"]] for r in real),
        f"synthetic |ratio-1| > {100 * SYNTH_RATIO_TOL:g} %": sum(any(f.startswith("ratio")
                                                                     for f in fails[r["row"]]) for r in synth),
        "raw0001 (+every2/3) APE > 0.05 m": sum(any(f.startswith("APE>") for f in fails[r["row"]])
                                               for r in rows if r["row"].startswith("raw0001")),
        "s2 APE > 0.43 m": sum(any(f.startswith("APE>") for f in fails[r["row"]]) for r in rows if r["row"] == "s2"),
    }
    return s


def format_summary(s: dict) -> list[str]:
    """Summary lines of a summarize() dict."""
    def g(label: str) -> str:
        v = s[f"geomean_{label}"]
        return f"{v:.4f} m" if v is not None else "–"

    lines = [f"- geometric mean of APE SE(3): all rows {g('all')} ({s['n_all']}), real {g('real')} ({s['n_real']}), "
             f"synthetic {g('synthetic')} ({s['n_synthetic']})"]
    if s["worst"] is not None:
        lines.append(f"- worst row by APE SE(3) per metre of GT path (static rows excluded): {s['worst'][1]} "
                     f"({1000 * s['worst'][0]:.2f} mm/m)")
    lines.append("- rows failing targets: " + ", ".join(f"{k}: {v}" for k, v in s["fail_counts"].items()))
    return lines


# -------------------------------------------------------------------------------------------------- output


def _fmt(v, spec: str, dash: str = "–") -> str:
    """A number formatted with `spec`, or a dash."""
    x = _num(v)
    return dash if x is None else format(x, spec)


def _ape(r: dict, key: str) -> str:
    """An APE cell: metres, or mm for static rows."""
    x = _num(r.get(key))
    if x is None:
        return "–"
    return f"{1000 * x:.2f} mm" if _is_static(r) else f"{x:.4f}"


def table_markdown(rows: list[dict], live_peers: bool) -> list[str]:
    """The suite table as Markdown lines."""
    head = ["row", "frames", "GT m", "APE SE(3) m", "APE Sim(3) m", "path ratio", "RPE 1f m", "KITTI t %",
            "KITTI r °/100m", "lost", "KF", "loops", "ms/frame", "LIBVISO2 stored", "ORB-SLAM3 stored"]
    if live_peers:
        head += ["LIBVISO2 APE", "LIBVISO2 ms", "ORB-SLAM3 APE", "ORB-SLAM3 ms"]
    head.append("fails")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["row"], _fmt(r.get("frames"), ".0f"), _fmt(r.get("gt_path_m"), ".3f" if _is_static(r) else ".1f"),
                 _ape(r, "ape_se3_m"), _ape(r, "ape_sim3_m"),
                 "–" if _is_static(r) else _fmt(r.get("path_ratio"), ".4f"), _ape(r, "rpe1_m"),
                 _fmt(r.get("kitti_t_pct"), ".2f"), _fmt(r.get("kitti_r_deg_100m"), ".2f"),
                 _fmt(r.get("lost"), ".0f"), _fmt(r.get("keyframes"), ".0f"), _fmt(r.get("loop_edges"), ".0f"),
                 _fmt(r.get("ms_median"), ".1f"), _ape(r, "libviso2_stored_ape_m"), _ape(r, "orbslam3_stored_ape_m")]
        if live_peers:
            cells += [_ape(r, "libviso2_ape_m"), _fmt(r.get("libviso2_ms"), ".1f"),
                      _ape(r, "orbslam3_ape_m"), _fmt(r.get("orbslam3_ms"), ".1f")]
        cells.append((r.get("fails") or "").replace(";", ", ") or "–")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def mean_over_seeds(per_seed: list[list[dict]]) -> list[dict]:
    """Per row (the seeds' result lists in one row order: run_row's dicts, or rows read back by read_csv), the mean
    of every numeric CSV column over the seeds that gave it, the first seed's text columns, every seed's errors;
    the targets re-checked on the means."""
    out = []
    for versions in zip(*per_seed):
        m = dict(versions[0])
        for k in CSV_FIELDS:
            if k in TEXT_FIELDS:
                continue
            vals = [_num(v.get(k)) for v in versions]
            vals = [x for x in vals if x is not None]
            if vals:
                m[k] = float(np.mean(vals))
        errors = [v["error"] for v in versions if v.get("error")]
        m["error"] = "; ".join(errors) if errors else None
        m["notes"] = [n for v in versions for n in v.get("notes", [])]
        m["fails"] = ";".join(row_failures(m))
        out.append(m)
    return out


def write_csv(path: Path, rows: list[dict]) -> None:
    """The rows as CSV (SI units: m, ms; empty where not applicable)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_FIELDS})


def read_csv(path: Path) -> list[dict]:
    """Rows of a suite CSV."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def git_commit() -> str:
    """Short HEAD commit, '+dirty' when vslam/ or scripts/ have uncommitted changes."""
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "vslam", "scripts"],
                               capture_output=True, text=True).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def source_digest() -> str:
    """Short SHA-256 of vslam/**/*.py as on disk (each run imports what is there when it starts)."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted((ROOT / "vslam").rglob("*.py")):
        h.update(str(f.relative_to(ROOT)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def compare(old_csv: Path, new_csv: Path) -> int:
    """Print per-row deltas of APE SE(3), Sim(3) and path ratio between two suite CSVs, and both summaries."""
    old = {r["row"]: r for r in read_csv(old_csv)}
    new = {r["row"]: r for r in read_csv(new_csv)}
    common = [k for k in new if k in old]
    print(f"compare {old_csv} -> {new_csv}")
    print("| row | APE SE(3) old | new | Δ % | APE Sim(3) old | new | Δ % | path ratio old | new | Δ |")
    print("|---|---|---|---|---|---|---|---|---|---|")

    def rel(a, b) -> str:
        a, b = _num(a), _num(b)
        return "–" if a is None or b is None or a == 0 else f"{100 * (b - a) / a:+.1f}"

    for k in common:
        o, n = old[k], new[k]
        ro, rn = _num(o.get("path_ratio")), _num(n.get("path_ratio"))
        static = _is_static(n)
        dr = "–" if ro is None or rn is None or static else f"{rn - ro:+.4f}"
        cells = [k, _ape(o, "ape_se3_m"), _ape(n, "ape_se3_m"), rel(o.get("ape_se3_m"), n.get("ape_se3_m")),
                 _ape(o, "ape_sim3_m"), _ape(n, "ape_sim3_m"), rel(o.get("ape_sim3_m"), n.get("ape_sim3_m")),
                 "–" if static else _fmt(ro, ".4f"), "–" if static else _fmt(rn, ".4f"), dr]
        print("| " + " | ".join(cells) + " |")
    only = sorted(set(old) ^ set(new))
    if only:
        print(f"rows in only one file (left out of the verdict): {', '.join(only)}")
    for label, path, rows in (("OLD", old_csv, old), ("NEW", new_csv, new)):
        print(f"\n{label} {path}:")
        print("\n".join(format_summary(summarize(list(rows.values())))))
    co, cn = summarize([old[k] for k in common]), summarize([new[k] for k in common])
    better_mean = co["geomean_all"] is not None and cn["geomean_all"] is not None and cn["geomean_all"] < co[
        "geomean_all"]
    # The worst row must not get worse: a row no candidate touches (a clip that collapses the same way, identical
    # APE) would otherwise veto every change.
    better_worst = co["worst"] is not None and cn["worst"] is not None and cn["worst"][0] <= co["worst"][0]
    same_worst = better_worst and cn["worst"][0] == co["worst"][0]
    no_new_failures = cn["fail_counts"]["run failed"] <= co["fail_counts"]["run failed"]

    def worst(s: dict) -> str:
        return "–" if s["worst"] is None else f"{s['worst'][1]} {1000 * s['worst'][0]:.2f} mm/m"

    keep = better_mean and better_worst and no_new_failures
    print(f"\nverdict on the {len(common)} common rows: geometric mean {_fmt(co['geomean_all'], '.4f')} -> "
          f"{_fmt(cn['geomean_all'], '.4f')} m ({'better' if better_mean else 'not better'}); worst row {worst(co)}"
          f" -> {worst(cn)} ({'unchanged' if same_worst else 'better' if better_worst else 'worse'}); failed runs "
          f"{co['fail_counts']['run failed']} -> {cn['fail_counts']['run failed']}: "
          f"{'KEEP the change' if keep else 'do not keep the change'}")
    return 0


# ---------------------------------------------------------------------------------------------------- main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options (see --help)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="YAML config passed to every `vslam run --config`")
    p.add_argument("--rows", help="only rows whose name matches (substring, or glob with *?[; comma-separated)")
    p.add_argument("--jobs", type=int, default=1, help="parallel runs (default 1; ms/frame only meaningful with 1)")
    p.add_argument("--work", type=Path, default=Path("/tmp/vslam-suite"),
                   help="work dir for views, synthetic clips and runs (default /tmp/vslam-suite)")
    p.add_argument("--out", type=Path, help="folder for suite.md and suite.csv (default the work dir)")
    p.add_argument("--peers", action="store_true",
                   help="also run LIBVISO2 and ORB-SLAM3 (../shared/peers/run.sh) on every real row's view")
    p.add_argument("--seeds", type=int, nargs="+", metavar="S",
                   help="run every row once per RANSAC seed (`vslam run --seed S`): per-seed tables "
                        "(suite_seedS.md/.csv) and suite.md/.csv with each row's mean over the seeds, which is what "
                        "--compare then judges (a change of about 1 %% is within one seed's noise)")
    p.add_argument("--list", action="store_true", help="list the rows (after --rows) and exit")
    p.add_argument("--compare", nargs=2, type=Path, metavar=("OLD.csv", "NEW.csv"),
                   help="print per-row deltas and both summaries of two suite CSVs, run nothing")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the suite (or compare two CSVs); returns the exit status."""
    args = parse_args(argv)
    if args.compare:
        for f in args.compare:
            if not f.is_file():
                print(f"error: {f} not found", file=sys.stderr)
                return 2
        return compare(*args.compare)
    if args.config is not None and not args.config.is_file():
        print(f"error: config {args.config} not found", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("error: --jobs must be >= 1", file=sys.stderr)
        return 2
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    out_dir = (args.out or work).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    config = args.config.resolve() if args.config else None
    rows, skipped = build_rows(work)
    for reason in skipped:
        print(f"skipped {reason}")
    rows = select_rows(rows, args.rows)
    if args.list:
        print("\n".join(r.name for r in rows))
        return 0
    if not rows:
        print(f"no rows match {args.rows!r}", file=sys.stderr)
        return 2
    commit = git_commit()
    digest0 = source_digest()
    load0 = os.getloadavg()
    started = datetime.now(timezone.utc)
    print(f"vslam suite: {len(rows)} rows, commit {commit}, config {config or 'defaults'}, --jobs {args.jobs}, "
          f"load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, vslam/ digest {digest0}, work {work}",
          flush=True)
    peers = PeerRunner() if args.peers else None
    print_lock = threading.Lock()

    def log(msg: str) -> None:
        with print_lock:
            print(msg, flush=True)

    t0 = time.perf_counter()
    seeds: list[int | None] = list(args.seeds) if args.seeds else [None]
    results: dict[tuple[str, int | None], dict] = {}
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(run_row, r, work, config, peers, sd): (r, sd) for sd in seeds for r in rows}
        for done, fut in enumerate(as_completed(futures), 1):
            row, sd = futures[fut]
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001
                res = {"row": row.name, "kind": row.kind, "static": row.static, "error": f"crashed: {e}",
                       "notes": []}
                res["fails"] = ";".join(row_failures(res))
            results[(row.name, sd)] = res
            name = row.name if sd is None else f"{row.name} (seed {sd})"
            msg = f"[{done}/{len(futures)}] {name}: APE SE(3) {_ape(res, 'ape_se3_m')}"
            msg += f", {res['wall_s']:.0f} s" if "wall_s" in res else ""
            if res.get("error"):
                msg += f" - {res['error']}"
            for note in res.get("notes", []):
                msg += f"\n    {note}"
            log(msg)
    elapsed = time.perf_counter() - t0
    per_seed = [[results[(r.name, sd)] for r in rows] for sd in seeds]
    ordered = per_seed[0] if args.seeds is None else mean_over_seeds(per_seed)
    load1 = os.getloadavg()
    over = "" if args.seeds is None else (
        f"; every row once per RANSAC seed {', '.join(map(str, seeds))} (`--seed`), each figure below the mean over "
        "the seeds (per seed: suite_seedS.md / .csv)")
    header = [
        f"# vslam benchmark suite ({started:%Y-%m-%d %H:%M} UTC, commit {commit})",
        "",
        f"`vslam run` with {('--config ' + str(config)) if config else 'the default config'}; {len(rows)} rows{over} "
        f"in {elapsed / 60:.1f} min with --jobs {args.jobs}; load average {load0[0]:.2f} at the start, "
        f"{load1[0]:.2f} at the end (1 min). ms/frame is the run's median (timing.json) and only meaningful with "
        "--jobs 1 on a quiet machine. APE is translation RMSE after SE(3) / Sim(3) Umeyama alignment; path ratio = "
        "estimate / GT path length on associated poses; RPE 1f is the 1-frame translation RMSE; the KITTI metric "
        "only where the GT path exceeds 100 m. Peers 'stored' are ../shared/data/peers trajectories evaluated by "
        "vslam.evaluation. Static rows show APE in mm and no path ratio.",
        "",
    ]
    digest1 = source_digest()
    if digest1 != digest0:
        header += [f"WARNING: vslam/ changed on disk during the suite (source digest {digest0} -> {digest1}): rows "
                   "may have run different code; re-run on a quiet tree.", ""]
    else:
        header[-2] += f" vslam/ source digest {digest0}, unchanged during the run."
    summary = summarize(ordered)
    lines = header + table_markdown(ordered, args.peers) + [""] + format_summary(summary)
    if args.seeds is not None:
        lines += ["", "Per seed:"]
        for sd, seed_rows in zip(seeds, per_seed):
            s_seed = summarize(seed_rows)
            lines += [f"- seed {sd}: " + "; ".join(x.lstrip("- ") for x in format_summary(s_seed)[:2])]
            (out_dir / f"suite_seed{sd}.md").write_text(
                "\n".join(header[:1] + [f"seed {sd}", ""] + table_markdown(seed_rows, args.peers) + [""]
                          + format_summary(s_seed)) + "\n")
            write_csv(out_dir / f"suite_seed{sd}.csv", seed_rows)
    notes = [f"- {r['row']}: {n}" for r in ordered for n in r.get("notes", [])]
    notes += [f"- {r['row']}: {r['error']}" for r in ordered if r.get("error")]
    if notes:
        lines += ["", "Notes:"] + notes
    text = "\n".join(lines) + "\n"
    print()
    print(text, end="")
    (out_dir / "suite.md").write_text(text)
    write_csv(out_dir / "suite.csv", ordered)
    print(f"wrote {out_dir / 'suite.md'} and {out_dir / 'suite.csv'}")
    return 1 if any(r.get("error") for r in ordered) else 0


if __name__ == "__main__":
    sys.exit(main())
