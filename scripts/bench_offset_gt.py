#!/usr/bin/env python
"""Does a clip's stereo calibration agree with its ground truth? The disparity offset its measurements need when
the keyframe poses are held at the ground truth, window by window, beside the offset vslam's self-calibration read.

    .venv/bin/python scripts/bench_offset_gt.py [CLIP ...] [--gt FILE] [--frames N] [--json OUT]

For each clip (default: the built-in sample, KITTI raw 0001 and KITTI odometry S2 from ../shared/data) the front-end
(`StereoOdometry`, defaults) runs over it and every disparity-offset window it forms (the self-calibration's
windows of keyframes, about 16 baselines of travel each; here over the whole clip, not only the first four) is
solved twice: as vslam does (poses free, slot 0 fixed: `solve_offset_problem`) and with every keyframe pose held
at the ground truth (`offset_given_poses`: points and one offset free). The second needs no motion estimate, so it
measures the rig: measured disparity = true disparity - delta. A rig whose projection matrices agree with its
ground truth gives delta ~ 0 (the synthetic sample: exact by construction); a constant offset, or a baseline or
ground-truth scale that disagrees, shows as delta away from 0 on every window (a pure scale error would also make
delta change with the windows' depths). The metric scale of any odometry on that clip is then off by about
delta / disparity, whatever the matcher.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views  # noqa: E402

from vslam.config import Config  # noqa: E402
from vslam.mapping.disparity_offset import (  # noqa: E402
    disparity_error_given_poses, offset_given_poses, solve_offset_problem)
from vslam.odometry import StereoOdometry  # noqa: E402

S2 = clip_views.S2
S2_GT = S2.parents[1] / "poses" / "S2.txt"


def default_clips() -> list[tuple[Path, Path | None]]:
    """(clip, ground truth or None = the clip's own) of the clips the report covers by default, where present."""
    clips: list[tuple[Path, Path | None]] = [(clip_views.SAMPLE, None)]
    if clip_views.RAW_0001.is_dir():
        clips.append((clip_views.RAW_0001, clip_views.RAW_0001_GT))
    if S2.is_dir():
        clips.append((S2, S2_GT if S2_GT.is_file() else None))
    return clips


OVERRIDES: list[str] = []  # --set SECTION.NAME=VALUE of FrontendParams fields, for every front-end made here


def recording_front_end(clip: Path, gt: Path | None, n_frames: int = 0):
    """The clip (first n_frames; 0 = all), its frame count, its ground-truth poses T_w_c (n, 4, 4) and a default
    front-end whose disparity-offset windows run along the whole clip and are recorded
    (`vo.mapping.offset.recorded`)."""
    seq = clip_views.open_clip(clip, gt)
    n = len(seq) if n_frames <= 0 else min(n_frames, len(seq))
    G = clip_views._ground_truth_poses(seq, np.arange(n))
    if G is None:
        raise SystemExit(f"{clip}: no ground truth for its frames (give --gt FILE)")
    cfg = Config()
    dp = cfg.frontend.disparity_offset
    dp.max_windows, dp.converged_sigma_px = 10**6, 0.0  # windows along the whole clip
    if OVERRIDES:
        import bench_step_scale
        bench_step_scale.apply_overrides(cfg.frontend, OVERRIDES)
    vo = StereoOdometry(seq.camera, cfg.frontend)
    vo.mapping.offset.recorded = []
    return seq, n, G, vo


def offset_windows(clip: Path, gt: Path | None, n_frames: int = 0) -> dict:
    """Run the front-end over `clip` (first n_frames; 0 = all) and solve every offset window with free and with
    ground-truth poses; returns {clip, frames, windows: [{frames, points, delta_free, sigma_free, delta_gt,
    sigma_gt, reduced_chi2_gt, mean_disparity}], weighted means}."""
    seq, n, G, vo = recording_front_end(clip, gt, n_frames)
    offset = vo.mapping.offset
    try:
        for i in range(n):
            f = seq[i]
            vo.process(f.index, f.left, f.right)
    finally:
        vo.close()
    rows = []
    for frames, prob in offset.recorded:
        free = solve_offset_problem(prob, seq.camera)
        d_gt, s_gt, chi2 = offset_given_poses(prob, G[frames], seq.camera)
        rows.append({"frames": [int(frames[0]), int(frames[-1])], "points": int(len(prob.points)),
                     "delta_free": float(free.delta), "sigma_free": float(free.sigma), "delta_gt": d_gt,
                     "sigma_gt": s_gt, "reduced_chi2_gt": chi2,
                     "mean_disparity": float(np.nanmean(prob.disparity))})
    out = {"clip": str(clip), "frames": n, "windows": rows}
    for key in ("gt", "free"):
        d = np.array([r[f"delta_{key}"] for r in rows])
        s = np.array([r[f"sigma_{key}"] for r in rows])
        ok = np.isfinite(s) & (s > 0)
        if ok.any():
            w = 1.0 / s[ok] ** 2
            out[f"delta_{key}"] = float(np.sum(w * d[ok]) / np.sum(w))
            out[f"sigma_{key}"] = float(1.0 / np.sqrt(np.sum(w)))
            out[f"scatter_{key}"] = float(np.std(d[ok])) if ok.sum() > 1 else float("nan")
    return out


DISPARITY_BANDS = (1.0, 5.0, 9.0, 13.0, 18.0, 27.0, 39.0, np.inf)  # px; 18 px ~ 40 baselines (the far flag)


def disparity_error_by_band(clip: Path, gt: Path | None, n_frames: int = 0, align_rows: bool = False,
                            poses: str = "gt") -> dict:
    """The front-end over `clip`, every offset window's stereo observations against the disparities its pixels and
    the ground-truth poses give (disparity_error_given_poses); per disparity band: observations, mean and median
    error (px), the depth error it makes (%), and a fit error = a + b d over all of them. `align_rows`: the right
    images lined up with the left ones first (vslam.calibration.row_alignment, fitted on 12 frames). `poses`
    "estimated": the run's own final keyframe poses instead of the ground truth (no ground truth used: a scale
    error of the run reads as b d, which the across-the-image fit then carries as a term of its own)."""
    seq, n, G, vo = recording_front_end(clip, gt, n_frames)
    fit = None
    if align_rows:
        import bench_row_alignment
        from vslam.calibration.row_alignment import RowAlignment, shift_rows

        r = bench_row_alignment.clip_row_alignment(clip, 12)
        fit = RowAlignment(r["offset_px"], r["slope_u"], r["slope_v"], r["median_px"], r["matches"])
    cam = seq.camera
    try:
        for i in range(n):
            f = seq[i]
            right = f.right if fit is None else shift_rows(f.right, fit, cam.cx, cam.cy, undo=True)
            vo.process(f.index, f.left, right)
    finally:
        vo.close()
    if poses == "estimated":
        by_frame = {kf.frame_index: kf.pose for kf in vo.log.keyframes}
        G = np.array([by_frame.get(i, np.full((4, 4), np.nan)) for i in range(n)])
    parts = [disparity_error_given_poses(prob, G[frames], seq.camera) for frames, prob in vo.mapping.offset.recorded
             if np.isfinite(G[frames]).all()]
    d = np.concatenate([p["d_true"] for p in parts])
    e = np.concatenate([p["error"] for p in parts])
    s = np.concatenate([p["sigma"] for p in parts])
    uv = np.concatenate([p["uv"] for p in parts])
    ps = np.concatenate([p["pixel_sigma"] for p in parts])
    ok = np.abs(e) < 2.0  # stereo mismatches
    d, e, s, uv, ps = d[ok], e[ok], s[ok], uv[ok], ps[ok]
    # Each error weighs by its whole variance: the prediction's plus the model's disparity noise.
    w = 1.0 / (s**2 + vo.params.stereo.disparity_sigma_px**2)
    bands = []
    for lo, hi in zip(DISPARITY_BANDS[:-1], DISPARITY_BANDS[1:]):
        m = (d >= lo) & (d < hi)
        if m.sum() < 20:
            continue
        mu = float(np.sum(w[m] * e[m]) / w[m].sum())
        spread = np.sqrt(np.sum(w[m] * (e[m] - mu) ** 2) / w[m].sum())
        n_eff = w[m].sum() ** 2 / np.sum(w[m] ** 2)
        bands.append({"band": [lo, hi], "n": int(m.sum()), "mean": mu, "sem": float(spread / np.sqrt(n_eff)),
                      "median": float(np.median(e[m])),
                      "depth_pct": float(-100 * np.sum(w[m] * e[m] / d[m]) / w[m].sum())})
    A = np.column_stack([np.ones(len(d)), d]) * np.sqrt(w)[:, None]
    coef = np.linalg.lstsq(A, e * np.sqrt(w), rcond=None)[0]
    # Across the image: error = a + c (u - cx) + g (v - cy) (c: the right image's horizontal scale against the
    # left one, about cx; a constant offset cannot express it), and the mean error per third of the width.
    A = np.column_stack([np.ones(len(d)), uv[:, 0] - cam.cx, uv[:, 1] - cam.cy]) * np.sqrt(w)[:, None]
    across = np.linalg.lstsq(A, e * np.sqrt(w), rcond=None)[0]
    # The same with a term in d (a scale error of the poses makes an error proportional to d), so that the column
    # term is read apart from the poses' scale.
    A = np.column_stack([np.ones(len(d)), d, uv[:, 0] - cam.cx, uv[:, 1] - cam.cy]) * np.sqrt(w)[:, None]
    across_d = np.linalg.lstsq(A, e * np.sqrt(w), rcond=None)[0]
    # Bands and columns together (one mean per disparity band + slopes across u and down v): whether the bands'
    # shape is the column term seen through where the bands lie in the image, or a term of its own.
    edges = np.array(DISPARITY_BANDS)
    band = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, len(edges) - 2)
    used = np.unique(band)
    A = np.column_stack([(band == b).astype(float) for b in used] + [uv[:, 0] - cam.cx, uv[:, 1] - cam.cy])
    joint = np.linalg.lstsq(A * np.sqrt(w)[:, None], e * np.sqrt(w), rcond=None)[0]
    joint_bands = {f"{edges[b]:g}-{edges[b + 1]:g}": float(v) for b, v in zip(used, joint[:len(used)])}
    thirds = []
    for k in range(3):
        m = (uv[:, 0] >= k * cam.width / 3) & (uv[:, 0] < (k + 1) * cam.width / 3)
        thirds.append({"n": int(m.sum()), "mean": float(np.sum(w[m] * e[m]) / max(w[m].sum(), 1e-12))})
    # By ORB level (from the observation's pixel sigma) and by the fractional part of the measured disparity
    # (a sub-pixel step that locks to whole pixels reads + on one side of .5 and - on the other), the error's
    # weighted mean minus the column fit's prediction (so the column term does not read as either).
    resid = e - (across[0] + across[1] * (uv[:, 0] - cam.cx) + across[2] * (uv[:, 1] - cam.cy))
    level = np.rint(np.log(ps / ps.min()) / np.log(vo.params.features.scale_factor)).astype(int)
    by_level = [{"level": int(k), "n": int((level == k).sum()),
                 "mean": float(np.sum(w[level == k] * e[level == k]) / w[level == k].sum()),
                 "resid": float(np.sum(w[level == k] * resid[level == k]) / w[level == k].sum())}
                for k in np.unique(level) if (level == k).sum() >= 50]
    frac = np.mod(e + d, 1.0)  # the measured disparity's fractional part
    by_frac = []
    for lo in (0.0, 0.25, 0.5, 0.75):
        m = (frac >= lo) & (frac < lo + 0.25)
        by_frac.append({"frac": [lo, lo + 0.25], "n": int(m.sum()),
                        "resid": float(np.sum(w[m] * resid[m]) / max(w[m].sum(), 1e-12))})
    return {"clip": str(clip), "frames": n, "windows": len(parts), "bands": bands,
            "by_level": by_level, "by_fraction": by_frac,
            "fit_offset_px": float(coef[0]), "fit_per_px": float(coef[1]),
            "across_offset_px": float(across[0]), "across_per_u": float(across[1]), "across_per_v": float(across[2]),
            "across_d_offset_px": float(across_d[0]), "across_d_per_d": float(across_d[1]),
            "across_d_per_u": float(across_d[2]), "across_d_per_v": float(across_d[3]), "poses": poses,
            "joint_bands": joint_bands, "joint_per_u": float(joint[-2]), "joint_per_v": float(joint[-1]),
            "thirds": thirds}


def print_bands(r: dict) -> None:
    """The per-band table of disparity_error_by_band."""
    src = "ground-truth" if r.get("poses", "gt") == "gt" else "the run's own estimated"
    print(f"\n{r['clip']} ({r['frames']} frames, {r['windows']} windows): measured - true disparity, the truth "
          f"from pixels and {src} poses")
    print("| true disparity (px) | observations | weighted mean ± s.e. (px) | median (px) | depth error (%) |")
    print("|---|---|---|---|---|")
    for b in r["bands"]:
        print(f"| {b['band'][0]:g}-{b['band'][1]:g} | {b['n']} | {b['mean']:+.3f} ± {b['sem']:.3f} | "
              f"{b['median']:+.3f} | {b['depth_pct']:+.2f} |")
    print(f"fit: error = {r['fit_offset_px']:+.4f} px + {r['fit_per_px'] * 1e3:+.2f}e-3 x d")
    print(f"across the image: error = {r['across_offset_px']:+.4f} px + {r['across_per_u'] * 1e3:+.3f}e-3 x (u - cx) "
          f"+ {r['across_per_v'] * 1e3:+.3f}e-3 x (v - cy); per third of the width (left, middle, right): "
          + ", ".join(f"{t['mean']:+.3f} px ({t['n']})" for t in r["thirds"]))
    print(f"with a term in d: error = {r['across_d_offset_px']:+.4f} px + {r['across_d_per_d'] * 1e3:+.2f}e-3 x d "
          f"+ {r['across_d_per_u'] * 1e3:+.3f}e-3 x (u - cx) + {r['across_d_per_v'] * 1e3:+.3f}e-3 x (v - cy) "
          f"(poses: {r['poses']})")
    print("by ORB level (mean / minus the column fit, px): " + ", ".join(
        f"L{b['level']} {b['mean']:+.3f} / {b['resid']:+.3f} ({b['n']})" for b in r["by_level"]))
    print("by the measured disparity's fractional part (minus the column fit, px): " + ", ".join(
        f"{b['frac'][0]:.2f}-{b['frac'][1]:.2f} {b['resid']:+.3f} ({b['n']})" for b in r["by_fraction"]))
    print("bands and columns fitted together: " + ", ".join(f"{k} px {v:+.3f}" for k, v in r["joint_bands"].items())
          + f"; {r['joint_per_u'] * 1e3:+.3f}e-3 x (u - cx), {r['joint_per_v'] * 1e3:+.3f}e-3 x (v - cy)")


def print_report(r: dict) -> None:
    """One table per clip and its weighted means."""
    print(f"\n{r['clip']} ({r['frames']} frames, {len(r['windows'])} windows)")
    print(f"{'frames':>11} {'points':>7} {'mean d px':>10} {'delta GT poses':>16} {'delta free poses':>18}")
    for w in r["windows"]:
        print(f"{w['frames'][0]:>5}-{w['frames'][1]:<5} {w['points']:>7} {w['mean_disparity']:>10.1f} "
              f"{w['delta_gt']:>+8.3f} ± {w['sigma_gt']:.3f} {w['delta_free']:>+10.3f} ± {w['sigma_free']:.3f}")
    if "delta_gt" in r:
        print(f"weighted mean: ground-truth poses {r['delta_gt']:+.3f} ± {r['sigma_gt']:.3f} px (window scatter "
              f"{r['scatter_gt']:.3f}); free poses {r.get('delta_free', float('nan')):+.3f} ± "
              f"{r.get('sigma_free', float('nan')):.3f} px")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("clips", nargs="*", help="stereo clips with ground truth (default: sample, raw 0001, S2)")
    ap.add_argument("--gt", default=None, help="ground-truth file (one clip only) when the clip has none of its own")
    ap.add_argument("--frames", type=int, default=0, help="first N frames (default all)")
    ap.add_argument("--json", default=None, help="also write the results as JSON here")
    ap.add_argument("--by-disparity", action="store_true",
                    help="instead: measured minus true disparity per disparity band, the truth from the points' "
                         "pixels and the ground-truth poses (no disparity)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.NAME=VALUE",
                    help="override a FrontendParams field, e.g. stereo.disparity_per_level_px=0.05 (repeatable)")
    ap.add_argument("--poses", choices=("gt", "estimated"), default="gt",
                    help="with --by-disparity: the poses the truth is triangulated at (estimated: the run's own final "
                         "keyframe poses, no ground truth)")
    ap.add_argument("--align-rows", action="store_true",
                    help="with --by-disparity: line the right images up with the left ones first")
    args = ap.parse_args(argv)
    OVERRIDES[:] = args.set
    if args.gt and len(args.clips) != 1:
        ap.error("--gt needs exactly one clip")
    clips = [(Path(c), Path(args.gt) if args.gt else None) for c in args.clips] or default_clips()
    results = []
    for clip, gt in clips:
        if args.by_disparity:
            r = disparity_error_by_band(clip, gt, args.frames, args.align_rows, args.poses)
            print_bands(r)
            results.append(r)
            continue
        r = offset_windows(clip, gt, args.frames)
        print_report(r)
        results.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
