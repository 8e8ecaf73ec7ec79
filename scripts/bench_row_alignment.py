#!/usr/bin/env python
"""Do a clip's rectified rows line up? The right image's sub-pixel row offset at stereo matches, fitted over the image.

    .venv/bin/python scripts/bench_row_alignment.py [CLIP ...] [--frames 12] [--json OUT]

For each clip (default: the built-in sample, KITTI raw 0001 and KITTI odometry S2 from ../shared/data) ORB features
of --frames evenly spread frames are matched left to right as `vslam run` matches them, the right image's row offset
at each match is read by a 2-D zero-mean SAD (`vslam.calibration.row_alignment`) and fitted as
dv = offset + slope_u (u - cx) + slope_v (v - cy), three rounds of line-up-and-measure-again. A rectified rig reads 0
(the renderer's sample does); a rig whose rectification is off reads a row offset, and its change across the image a
relative roll (slope_u, rad) of the two rectified cameras. The stereo matcher searches one row only: on surfaces
whose disparity changes down the image (the road), an offset of dv rows is a disparity error of about (b / h) dv px.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views  # noqa: E402

from vslam.calibration.row_alignment import estimate_row_alignment  # noqa: E402
from vslam.params import FrontendParams  # noqa: E402
from vslam.tracking.features import OrbExtractor, pyramid_scales  # noqa: E402
from vslam.tracking.stereo_matching import match_stereo  # noqa: E402


def default_clips() -> list[Path]:
    """The clips the report covers by default, where present."""
    clips = [clip_views.SAMPLE]
    clips += [c for c in (clip_views.RAW_0001, clip_views.S2) if c.is_dir()]
    return clips


def clip_row_alignment(clip: Path, n_frames: int) -> dict:
    """Row alignment of `clip` from n_frames evenly spread frames: {clip, frames, matches, offset_px, slope_u,
    slope_v, median_px, left_edge_px, right_edge_px} (edges: the fit at the first / last column, centre row)."""
    seq = clip_views.open_clip(clip)
    p = FrontendParams()
    ex, scales, cam = OrbExtractor(p.features), pyramid_scales(p.features), seq.camera
    frames = np.unique(np.linspace(0, len(seq) - 1, max(1, n_frames)).round().astype(int))
    pairs = []
    for i in tqdm(frames, desc=clip.name, unit="frame", file=sys.stderr, leave=False):
        fr = seq[int(i)]
        fl = ex.extract(fr.left)
        d = match_stereo(fl, ex.extract(fr.right), fr.left, fr.right, cam, p.stereo, scales)
        k = np.flatnonzero(d.valid)
        pairs.append((fr.left, fr.right, fl.uv[k, 0], fl.uv[k, 1], d.u_right[k]))
    fit = estimate_row_alignment(pairs, cam.cx, cam.cy)
    edges = fit.at(np.array([0.0, cam.width - 1.0]), np.full(2, cam.cy), cam.cx, cam.cy)
    return {"clip": str(clip), "frames": len(frames), "matches": fit.n, "offset_px": fit.offset_px,
            "slope_u": fit.slope_u, "slope_v": fit.slope_v, "median_px": fit.median_px,
            "left_edge_px": float(edges[0]), "right_edge_px": float(edges[1])}


def main(argv: list[str] | None = None) -> int:
    """Print (and optionally write as JSON) each clip's row alignment; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("clips", nargs="*", type=Path, help="stereo clip folders (default: sample, raw 0001, S2)")
    ap.add_argument("--frames", type=int, default=12, help="frames per clip, evenly spread (default 12)")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    rows = [clip_row_alignment(c, args.frames) for c in (args.clips or default_clips())]
    print("| clip | frames | matches | row offset (px) | slope across u (px/px) | slope down v (px/px) "
          "| left / right edge (px) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {Path(r['clip']).name} | {r['frames']} | {r['matches']} | {r['offset_px']:+.3f} "
              f"| {r['slope_u'] * 1e3:+.3f}e-3 | {r['slope_v'] * 1e3:+.3f}e-3 "
              f"| {r['left_edge_px']:+.2f} / {r['right_edge_px']:+.2f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
