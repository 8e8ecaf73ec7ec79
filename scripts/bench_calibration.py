#!/usr/bin/env python
"""Corner refinement and calibration against exact truth: vslam's pipeline beside OpenCV's standard choices.

    .venv/bin/python scripts/bench_calibration.py [--views N] [--quick] [--seeds S ...] [--jobs J] [--real DIR]
                                                  [--json OUT]

Synthetic stereo views of a chessboard (and a ChArUco board) are rendered by `vslam.simulation.boards_render`
with a known distorted rig over a grid of conditions: defocus blur (Gaussian sigma px) x square size (px) x sensor
noise (grey levels), plus JPEG levels; vignetting 0.25 throughout. Per condition and per method it prints the
corner error against the true projections (mean, p95 px; 'found' = images where the board was detected) and the
error of the calibration made from those corners by vslam's own solver (`calibrate_stereo`, the same for every
method): fx %, cx px and k1 (worst of both cameras), baseline %, rotation deg. 'smooth' is the median over images
of corner_refinement.fit_absorbed_excess: the part of the corner error that a planar-board fit absorbs, over what
uncorrelated scatter of the same size would leave there (~1: scatter; > 1: a bias smooth over the board, which
moves the calibration while the fit, and so any choice made by the fit, cannot see it).

Methods (the same quad detection is shared by the cornerSubPix ones, as a user of OpenCV would run it):
  vslam     `vslam.calibration.boards.detect_board` (what `vslam calibrate` uses)
  sp5       cv2.findChessboardCorners + cv2.cornerSubPix(winSize=(5, 5)) (an 11x11 px window)
  sp11      cv2.findChessboardCorners + cv2.cornerSubPix(winSize=(11, 11)) (23x23 px, the OpenCV tutorials')
  sb        cv2.findChessboardCornersSB(NORMALIZE | EXHAUSTIVE | ACCURACY)
For ChArUco: vslam, `charuco` (cv2.aruco.CharucoDetector's corners), sp5 / sp11 (those corners refined again).

With several --seeds every condition is drawn once per seed (other board poses, other noise). 8 views give
calibration errors of a few hundredths of a percent whose draw-to-draw scatter is as large as the differences
between methods, so per condition the bench then prints each method's mean and SD over the seeds, and for fx and
baseline the difference d = vslam - (best of OpenCV's three in the same draw): its mean, its standard error, how
many draws vslam was no worse, and whether the mean is significant (|mean d| > t(0.975, seeds - 1) SE, a
two-sided paired t-test at 5 %; use 5 or more seeds).

With --real DIR (a folder of left*.jpg/right*.jpg of a 9x6 chessboard, e.g. ../shared/data/stereo_calibration/
chessboard_9x6_640x512) each method also calibrates that set: stereo RMS, baseline (squares), rectified mean |dy|.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vslam.calibration.boards import (  # noqa: E402
    Board, Detection, detect_board, find_charuco, refine_chessboard,
)
from vslam.calibration.corner_refinement import fit_absorbed_excess  # noqa: E402
from vslam.calibration.stereo import calibrate_stereo  # noqa: E402
from vslam.errors import VslamError  # noqa: E402
from vslam.simulation.boards_render import (  # noqa: E402
    Optics, board_for_square_px, default_rig, image_size_for_square_px, render_board_set, with_optics,
)

_CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
_QUAD_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
_SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
CHESS_METHODS = ("vslam", "sp5", "sp11", "sb")
CHARUCO_METHODS = ("vslam", "charuco", "sp5", "sp11")
OPENCV = {"chess": ("sp5", "sp11", "sb"), "public": ("sp5", "sp11", "sb"), "charuco": ("charuco", "sp5", "sp11")}
VIGNETTING = 0.25


@dataclass(frozen=True)
class Condition:
    """One cell of the grid: board kind, square size px, blur sigma px, noise sigma grey levels, JPEG quality.

    kind 'public' is a set like OpenCV's 13-pair stereo sample: 640x480, a 9x6 chessboard of 30 mm squares with
    squares about 30 px wide, a 0.10 m baseline (3.33 squares), 13 pairs.
    """

    kind: str
    square_px: float
    blur_px: float
    noise_grey: float
    jpeg: int = 100

    def label(self) -> str:
        """Short printable name."""
        j = f" jpeg{self.jpeg}" if self.jpeg < 100 else ""
        return f"{self.kind} sq{self.square_px:g} blur{self.blur_px:g} noise{self.noise_grey:g}{j}"


def default_grid(quick: bool = False, blurs: list[float] | None = None,
                 squares: list[float] | None = None, chess_only: bool = False) -> list[Condition]:
    """The benchmark's conditions: blur x square size x noise for the chessboard, JPEG levels, ChArUco cells
    (`chess_only`: the first alone)."""
    b0, s0, noises = ((0.0, 2.5), (12, 25, 50, 90), (0.0, 4.0)) if not quick else ((0.0, 2.5), (12, 50), (3.0,))
    blurs, squares = blurs or b0, squares or s0
    grid = [Condition("chess", s, b, n) for s, b, n in itertools.product(squares, blurs, noises)]
    if chess_only:
        return grid
    grid += [Condition("chess", 25, 1.0, 2.0, q) for q in ((90, 60) if not quick else (60,))]
    grid += [Condition("charuco", s, 1.0, 2.0) for s in ((25, 50) if not quick else (50,))]
    grid += [Condition("public", 30, 1.0, 2.0, 85)]
    return grid


def _subpix(grey: np.ndarray, corners: np.ndarray, half: int) -> np.ndarray:
    """cv2.cornerSubPix with winSize (half, half) on (N, 2) corners."""
    c = np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2).copy()
    return cv2.cornerSubPix(grey, c, (half, half), (-1, -1), _CRIT).reshape(-1, 2)


def detect_all(grey: np.ndarray, board: Board) -> dict[str, Detection | None]:
    """Every method's detection of the board in one grey image (None where that method finds no board)."""
    if board.charuco:
        base = find_charuco(grey, board, refine=False)
        out: dict[str, Detection | None] = {"vslam": detect_board(grey, board), "charuco": base}
        for name, half in (("sp5", 5), ("sp11", 11)):
            out[name] = None if base is None else Detection(_subpix(grey, base.corners, half), base.ids)
        return out
    size = board.inner_size
    ids = np.arange(size[0] * size[1], dtype=np.int32)
    ok, quad = cv2.findChessboardCorners(grey, size, flags=_QUAD_FLAGS)
    quad = quad.reshape(-1, 2) if ok else None
    ok, sb = cv2.findChessboardCornersSB(grey, size, flags=_SB_FLAGS)
    sb = sb.reshape(-1, 2).astype(np.float32) if ok else None
    out: dict[str, Detection | None] = {"vslam": None}
    # vslam's find_chessboard, sharing this image's two detector calls.
    if quad is not None or sb is not None:
        c, info = refine_chessboard(grey, sb if sb is not None else quad, size, sb)
        out["vslam"] = Detection(c, ids, info)
    for name, half in (("sp5", 5), ("sp11", 11)):
        out[name] = None if quad is None else Detection(_subpix(grey, quad, half), ids)
    out["sb"] = Detection(sb, ids) if sb is not None else None
    return out


def in_truth_order(det: Detection, truth: np.ndarray, board: Board) -> np.ndarray:
    """A detection's corners (N, 2) float64 in the order of truth[det.ids] (a chessboard may be listed either way
    round)."""
    c = det.corners.astype(np.float64)
    if not board.charuco:
        t = truth[det.ids]
        if np.linalg.norm(c[::-1] - t, axis=1).mean() < np.linalg.norm(c - t, axis=1).mean():
            c = c[::-1]
    return c


def corner_errors(det: Detection, truth: np.ndarray, board: Board) -> np.ndarray:
    """Per-corner distances (px) of a detection to the true corners."""
    return np.linalg.norm(in_truth_order(det, truth, board) - truth[det.ids], axis=1)


def smooth_excess(det: Detection, truth: np.ndarray, board: Board, image_size: tuple[int, int]) -> float:
    """corner_refinement.fit_absorbed_excess of one detection: ~1 when its error is scatter, > 1 when part of it is
    a bias smooth over the board, which the board fit (and so vslam's choice) cannot see."""
    xy = board.object_points()[det.ids, :2].astype(np.float64)
    return fit_absorbed_excess(in_truth_order(det, truth, board), truth[det.ids], xy, image_size)


def calibration_errors(board: Board, rig, left: list, right: list) -> dict[str, float]:
    """fx % / cx px / k1 (worst camera), baseline %, rotation deg of calibrate_stereo on these detections."""
    try:
        res = calibrate_stereo(board, left, right, rig.image_size, min_pairs=5)
    except VslamError:
        return {k: float("nan") for k in ("fx_pct", "cx_px", "k1", "baseline_pct", "rot_deg", "stereo_rms_px",
                                          "baseline_squares", "rect_dy_px")}
    c = res.calibration
    fx = max(abs(c.K1[0, 0] / rig.K_left[0, 0] - 1), abs(c.K2[0, 0] / rig.K_right[0, 0] - 1)) * 100
    cx = max(abs(c.K1[0, 2] - rig.K_left[0, 2]), abs(c.K2[0, 2] - rig.K_right[0, 2]))
    k1 = max(abs(c.D1[0] - rig.D_left[0]), abs(c.D2[0] - rig.D_right[0]))
    base = abs(c.baseline_m / rig.baseline_m - 1) * 100
    dR = c.R @ rig.R.T
    rot = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    return {"fx_pct": fx, "cx_px": cx, "k1": k1, "baseline_pct": base, "rot_deg": rot, "stereo_rms_px": c.rms_px,
            "baseline_squares": c.baseline_m / board.square_m,
            "rect_dy_px": float(np.mean(np.abs(res.rectified_errors_all_px)))}


def run_condition(cond: Condition, views_cache: dict, n_views: int, seed: int) -> dict[str, dict]:
    """Render (clean renders cached per board and square size), detect with every method, calibrate; per method
    {found, corner_mean_px, corner_p95_px, fx_pct, cx_px, k1, baseline_pct, rot_deg}."""
    if cond.kind == "public":
        size, board, n_views = (640, 480), Board(9, 6, 0.03), 13
    else:
        size = image_size_for_square_px(cond.square_px)
        board = board_for_square_px(cond.square_px, size, charuco=cond.kind == "charuco")
    rig = default_rig(size)
    key = (cond.kind, cond.square_px)
    if key not in views_cache:
        views_cache[key] = render_board_set(board, rig, n_views, cond.square_px, Optics(), seed=seed)
    rng = np.random.default_rng(seed + 1)
    optics = Optics(cond.blur_px, cond.noise_grey, VIGNETTING, cond.jpeg)
    methods = CHARUCO_METHODS if board.charuco else CHESS_METHODS
    dets = {m: ([], []) for m in methods}
    errs: dict[str, list] = {m: [] for m in methods}
    smooth: dict[str, list] = {m: [] for m in methods}
    for view in views_cache[key]:
        v = with_optics(view, optics, rng)
        for side, (img, truth) in enumerate(((v.left, v.corners_left), (v.right, v.corners_right))):
            for m, d in detect_all(img, board).items():
                dets[m][side].append(d)
                if d is not None:
                    errs[m].append(corner_errors(d, truth, board))
                    smooth[m].append(smooth_excess(d, truth, board, size))
    out = {}
    for m in methods:
        e = np.concatenate(errs[m]) if errs[m] else np.array([np.nan])
        found = sum(d is not None for d in dets[m][0] + dets[m][1])
        out[m] = {"found": found, "images": 2 * len(views_cache[key]), "corner_mean_px": float(np.mean(e)),
                  "corner_p95_px": float(np.percentile(e, 95)) if errs[m] else float("nan"),
                  "smooth_excess": float(np.nanmedian(smooth[m])) if smooth[m] else float("nan"),
                  **calibration_errors(board, rig, *dets[m])}
    return out


def _task(args: tuple) -> list[tuple[Condition, int, dict]]:
    """One seed's conditions that share a board and square size (one render cache): [(condition, seed, result)]."""
    conds, n_views, seed = args
    cache: dict = {}
    return [(c, seed, run_condition(c, cache, n_views, seed)) for c in conds]


def run_grid(grid: list[Condition], n_views: int, seeds: list[int], jobs: int):
    """Every (condition, seed) result, in grid order then seed order; conditions sharing a render run together."""
    groups: dict[tuple, list[Condition]] = {}
    for c in grid:
        groups.setdefault((c.kind, c.square_px), []).append(c)
    tasks = [(conds, n_views, s) for s in seeds for conds in groups.values()]
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs) as pool:
            done = [r for rs in pool.map(_task, tasks) for r in rs]
    else:
        done = [r for t in tasks for r in _task(t)]
    index = {(c, s): r for c, s, r in done}
    return [(c, [(s, index[(c, s)]) for s in seeds]) for c in grid]


def seed_summary(cond: Condition, runs: list[tuple[int, dict]]) -> dict:
    """Over the seeds of one condition: per method mean / SD of corner mean, fx %, baseline %; per metric the
    difference vslam - best OpenCV choice in the same draw (mean, SE, draws no worse, significant at 5 %)."""
    ref = OPENCV[cond.kind]
    out: dict = {"methods": {}, "vs_best": {}, "vs_best_mean": {}}
    for m in runs[0][1]:
        out["methods"][m] = {k: (float(np.nanmean(v)), float(np.nanstd(v, ddof=1)) if len(v) > 1 else float("nan"))
                             for k in ("corner_mean_px", "fx_pct", "baseline_pct")
                             for v in [np.array([r[m][k] for _, r in runs])]}
    for key in ("corner_mean_px", "fx_pct", "baseline_pct"):
        d = []
        for _, r in runs:
            vals = [r[m][key] for m in ref if np.isfinite(r[m][key])]
            if vals and np.isfinite(r["vslam"][key]):
                d.append(r["vslam"][key] - min(vals))
        d = np.array(d)
        se = float(np.std(d, ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        mean = float(d.mean()) if len(d) else float("nan")
        from scipy.stats import t as student_t

        sig = bool(len(d) > 1 and abs(mean) > student_t.ppf(0.975, len(d) - 1) * se)
        out["vs_best"][key] = {"mean": mean, "se": se, "no_worse": int((d <= 1e-9).sum()), "draws": int(len(d)),
                               "verdict": ("worse" if mean > 0 else "better") if sig else "within spread"}
        # The target read on the means: vslam's mean over the draws against the best OpenCV choice's own
        # mean over the same draws.
        means = {m: out["methods"][m][key][0] for m in ref if np.isfinite(out["methods"][m][key][0])}
        best_m = min(means, key=means.__getitem__) if means else None
        v_mean = out["methods"]["vslam"][key][0]
        ok = best_m is None or (np.isfinite(v_mean) and v_mean <= means[best_m] + 1e-12)
        out["vs_best_mean"][key] = {"vslam": v_mean, "best": means.get(best_m, float("nan")), "best_method": best_m,
                                    "ok": bool(ok)}
    return out


def real_set(folder: Path) -> dict[str, dict]:
    """Every chessboard method calibrating a real 9x6 set: stereo RMS px, baseline in squares, mean |dy| px."""
    from vslam.calibration.images import pair_images, read_grey

    pairs = pair_images(str(folder / "left*.jpg"), str(folder / "right*.jpg"))
    board = Board(9, 6, 1.0)
    dets = {m: ([], []) for m in CHESS_METHODS}
    size = None
    for lp, rp in pairs:
        for side, p in enumerate((lp, rp)):
            g = read_grey(p)
            size = (g.shape[1], g.shape[0])
            for m, d in detect_all(g, board).items():
                dets[m][side].append(d)
    out = {}
    for m in CHESS_METHODS:
        try:
            r = calibrate_stereo(board, *dets[m], size)
        except VslamError as exc:
            out[m] = {"error": str(exc)}
            continue
        out[m] = {"pairs": len(r.used), "stereo_rms_px": r.calibration.rms_px, "left_rms_px": r.left.rms_px,
                  "baseline_squares": r.calibration.baseline_m,
                  "rect_mean_abs_dy_px": float(np.mean(np.abs(r.rectified_errors_all_px)))}
    return out


def _fmt(x: float, nd: int = 3) -> str:
    return "   nan" if not np.isfinite(x) else f"{x:.{nd}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=8, help="stereo views per condition (default 8)")
    ap.add_argument("--seed", type=int, default=0, help="the draw of board poses and noise (one seed)")
    ap.add_argument("--seeds", type=int, nargs="+", help="several draws: per-seed tables and the spread over them")
    ap.add_argument("--jobs", type=int, default=1, help="processes (one per board size and seed at a time)")
    ap.add_argument("--quick", action="store_true", help="a small grid of 6 conditions")
    ap.add_argument("--blur", type=float, nargs="+", help="chessboard blur sigmas (px) instead of the default grid's")
    ap.add_argument("--squares", type=float, nargs="+", help="square sizes (px) instead of the default grid's")
    ap.add_argument("--chess-only", action="store_true", help="only the blur x square x noise chessboard cells")
    ap.add_argument("--real", type=Path, help="also calibrate this real 9x6 chessboard folder with every method")
    ap.add_argument("--json", type=Path, help="write every number to this JSON file")
    args = ap.parse_args(argv)

    grid = default_grid(args.quick, args.blur, args.squares, args.chess_only)
    seeds = args.seeds or [args.seed]
    results = []
    t0 = time.time()
    hdr = f"{'method':8s} {'found':>7s} {'mean px':>8s} {'p95 px':>8s} {'fx %':>7s} {'cx px':>7s} {'k1':>7s} " \
          f"{'base %':>7s} {'rot deg':>8s} {'RMS px':>7s} {'|dy| px':>7s} {'B sq':>6s} {'smooth':>6s}"
    wins = {"corner": 0, "fx": 0, "baseline": 0}
    draws = 0
    summaries = []
    for cond, runs in run_grid(grid, args.views, seeds, args.jobs):
        for seed, res in runs:
            results.append({"condition": asdict(cond), "seed": seed, "methods": res})
            print(f"\n{cond.label()}" + (f" seed {seed}" if len(seeds) > 1 else "") + f"\n{hdr}")
            for m, r in res.items():
                print(f"{m:8s} {r['found']:3d}/{r['images']:<3d} {_fmt(r['corner_mean_px']):>8s} "
                      f"{_fmt(r['corner_p95_px']):>8s} {_fmt(r['fx_pct']):>7s} {_fmt(r['cx_px'], 2):>7s} "
                      f"{_fmt(r['k1'], 4):>7s} {_fmt(r['baseline_pct']):>7s} {_fmt(r['rot_deg'], 4):>8s} "
                      f"{_fmt(r['stereo_rms_px']):>7s} {_fmt(r['rect_dy_px']):>7s} {_fmt(r['baseline_squares']):>6s} "
                      f"{_fmt(r['smooth_excess'], 2):>6s}")
            ref = OPENCV[cond.kind]
            verdict = []
            draws += 1
            for key, name in (("corner_mean_px", "corner"), ("fx_pct", "fx"), ("baseline_pct", "baseline")):
                best = np.nanmin([res[m][key] for m in ref]) if any(np.isfinite(res[m][key]) for m in ref) else np.nan
                ok = not np.isfinite(best) or (np.isfinite(res["vslam"][key]) and res["vslam"][key] <= best + 1e-9)
                wins[name] += ok
                verdict.append(f"{name} {'<=' if ok else '>'} best OpenCV ({_fmt(res['vslam'][key])} vs {_fmt(best)})")
            print("vslam: " + "; ".join(verdict))
        if len(seeds) > 1:
            summ = seed_summary(cond, runs)
            summaries.append({"condition": asdict(cond), **summ})
    print(f"\nvslam no worse than the best of OpenCV's three: corner error {wins['corner']}/{draws}, fx {wins['fx']}/"
          f"{draws}, baseline {wins['baseline']}/{draws} (conditions x seeds; {time.time() - t0:.0f} s)")
    if summaries:
        print(f"\nover seeds {seeds}: mean (SD) per method; d = vslam - best OpenCV in the same draw, mean +- SE, "
              f"draws no worse, verdict (paired t-test, 5 %)")
        for s_, cond in zip(summaries, grid):
            ms = s_["methods"]
            cells = "  ".join(f"{m} fx {ms[m]['fx_pct'][0]:.3f}({ms[m]['fx_pct'][1]:.3f}) base "
                              f"{ms[m]['baseline_pct'][0]:.3f}({ms[m]['baseline_pct'][1]:.3f})" for m in ms)
            print(f"\n{cond.label()}: {cells}")
            for key, name in (("corner_mean_px", "corner px"), ("fx_pct", "fx %"), ("baseline_pct", "base %")):
                v, b = s_["vs_best"][key], s_["vs_best_mean"][key]
                print(f"  {name:9s} d {v['mean']:+.4f} +- {v['se']:.4f}  no worse {v['no_worse']}/{v['draws']}  "
                      f"{v['verdict']:13s}  mean {b['vslam']:.4f} {'<=' if b['ok'] else '> '} best-of-three mean "
                      f"{b['best']:.4f} ({b['best_method']})")
        met = [all(s_["vs_best_mean"][k]["ok"] for k in s_["vs_best_mean"]) for s_ in summaries]
        counts = {k: sum(s_["vs_best_mean"][k]["ok"] for s_ in summaries) for k in ("corner_mean_px", "fx_pct",
                                                                                     "baseline_pct")}
        print(f"\nmean over the draws <= the best OpenCV choice's mean: corner {counts['corner_mean_px']}/{len(met)}, "
              f"fx {counts['fx_pct']}/{len(met)}, baseline {counts['baseline_pct']}/{len(met)}; all three on "
              f"{sum(met)}/{len(met)} conditions"
              + ("" if all(met) else ": not on " + ", ".join(c.label() for c, ok in zip(grid, met) if not ok)))
    real = None
    if args.real:
        real = real_set(args.real)
        print(f"\nreal set {args.real}")
        for m, r in real.items():
            if "error" in r:
                print(f"{m:8s} {r['error']}")
            else:
                print(f"{m:8s} pairs {r['pairs']:2d}  stereo RMS {r['stereo_rms_px']:.3f} px  left RMS "
                      f"{r['left_rms_px']:.3f} px  baseline {r['baseline_squares']:.4f} squares  rectified mean "
                      f"|dy| {r['rect_mean_abs_dy_px']:.3f} px")
    if args.json:
        args.json.write_text(json.dumps({"grid": results, "seed_summary": summaries, "real": real,
                                              "views": args.views, "seeds": seeds}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
