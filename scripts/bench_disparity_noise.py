#!/usr/bin/env python
"""The rig's disparity noise, read from the windowed BA's residuals at its solutions, per ORB octave.

    python scripts/bench_disparity_noise.py VIEW [VIEW ...] [--frames N] [--set section.name=value ...]

VIEW is a clip folder (a sequence `vslam run` reads, e.g. a view made by scripts/clip_views.py under bench_suite.py's
work dir, or a synthetic clip). `StereoOdometry` (defaults with map.point_depth_debias_measured on, or --set
overrides) runs over the first N frames; at every applied bundle adjustment the stereo inlier observations' measured
minus predicted disparities are collected with their octave and their point's number of stereo observations N.
Printed per octave, for near points (disparity sigma of the model) and far ones (its far factor wider): the count,
the median residual (px) and the noise sigma (px) as mapping/disparity_noise.py reads it (median of r^2 N / (N-1)
over chi2(1)'s median; for far points, whose depth the triangulation sets, the N / (N-1) factor overstates it), and
the online estimate DisparityNoise reached at the end against the model's disparity_sigma_px x octave scale.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views  # noqa: E402
from bench_step_scale import apply_overrides  # noqa: E402

from vslam.mapping import local_mapping  # noqa: E402
from vslam.mapping.disparity_noise import CHI2_1_MEDIAN, disparity_residuals  # noqa: E402
from vslam.odometry import StereoOdometry  # noqa: E402
from vslam.params import FrontendParams  # noqa: E402
from vslam.tracking.features import pyramid_scales  # noqa: E402


def collect(view: Path, params: FrontendParams, frames: int) -> tuple[dict[str, np.ndarray], float]:
    """Residuals (px), octave, point slot offset per BA, far flag of every applied BA's stereo inlier observations
    over `view`'s first `frames` frames, and the online sigma estimate at the end (px)."""
    seq = clip_views.open_clip(view)
    vo = StereoOdometry(seq.camera, params)
    rows: list[tuple[np.ndarray, ...]] = []
    base = [0]
    apply = vo.mapping._apply_bundle

    def recording(job, res) -> None:
        """Record the job's residuals at its solution, then apply it as local mapping does."""
        p = job.problem
        use = p.stereo & res.inliers
        r = disparity_residuals(p.kf[use], p.pt[use], p.meas[use], res.poses, res.points, seq.camera)
        octave = np.zeros(len(p.kf), np.int64)
        for slot, kf in enumerate(job.window + job.fixed_kfs):
            m = job.kf_slot == slot
            octave[m] = (kf.features.octave[job.feat[m]] if slot < len(job.window) else kf.kept.octave[job.feat[m]])
        far = np.broadcast_to(p.sigma_d, p.stereo.shape) > params.stereo.disparity_sigma_px
        rows.append((r, octave[use], p.pt[use] + base[0], far[use]))
        base[0] += len(p.points)
        apply(job, res)

    vo.mapping._apply_bundle = recording
    try:
        for i in tqdm(range(min(frames, len(seq))), desc=view.name, unit="frame", file=sys.stderr, leave=False):
            fr = seq[i]
            vo.process(i, fr.left, fr.right)
    finally:
        vo.close()
    if not rows:
        raise SystemExit(f"{view}: no bundle adjustment was applied (too few frames?)")
    keys = ("residual", "octave", "point", "far")
    return {k: np.concatenate([r[j] for r in rows]) for j, k in enumerate(keys)}, vo.mapping.disparity_noise.sigma_px


def main() -> None:
    """Print the per-octave disparity noise of each view."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("views", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=10**9, help="first N frames of each view (default all)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="section.name=value")
    args = ap.parse_args()
    for view in args.views:
        params = FrontendParams()
        params.map.point_depth_debias_measured = True
        params = apply_overrides(params, args.overrides)
        scales = pyramid_scales(params.features)
        data, online = collect(view, params, args.frames)
        print(f"{view.name}: {len(data['residual'])} stereo inlier observations; online sigma {online:.3f} px "
              f"(model {params.stereo.disparity_sigma_px:.2f} px x octave scale)")
        print("| octave | model sigma px | near: n | median px | sigma px | far: n | median px | sigma px |")
        print("|---|---|---|---|---|---|---|---|")
        n_obs = np.bincount(data["point"])[data["point"]]  # each point's stereo observations in its BA
        r = data["residual"]
        for lev in range(len(scales)):
            cells = [str(lev), f"{params.stereo.disparity_sigma_px * scales[lev]:.3f}"]
            for far in (False, True):
                m = (data["octave"] == lev) & (data["far"] == far) & (n_obs >= 2) & np.isfinite(r)
                n = int(m.sum())
                var = np.median(r[m] ** 2 * n_obs[m] / (n_obs[m] - 1.0)) / CHI2_1_MEDIAN if n else 0.0
                cells += [str(n), f"{np.median(r[m]):+.3f}" if n else "-", f"{np.sqrt(var):.3f}" if n else "-"]
            print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
