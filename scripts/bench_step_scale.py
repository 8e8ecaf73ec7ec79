#!/usr/bin/env python
"""Which map points set the scale of each tracked step? Every tracked frame re-solved on classes of its inliers.

    .venv/bin/python scripts/bench_step_scale.py VIEW [VIEW ...] [--set section.name=value ...]

VIEW is a clip with ground truth, e.g. a view made by scripts/clip_views.py (every 3rd frame of KITTI raw 0001 under
bench_suite.py's work dir). `StereoOdometry` (defaults, or --set overrides of FrontendParams fields) runs over it;
after each frame's tracking, before local mapping, the motion-only refinement is solved again from the tracked pose
on classes of that frame's inliers (map-point depth in the frame below / beyond far_baselines, current ORB octave 0 /
>= 1), and the step from the previous keyframe is compared with the full solve (mm) and with the ground truth's step
(%). Printed per class: mean and median over the frames with >= 30 points in the class, and points per frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views  # noqa: E402

from vslam.geometry.se3 import se3_inverse  # noqa: E402
from vslam.odometry import StereoOdometry  # noqa: E402
from vslam.params import FrontendParams  # noqa: E402
from vslam.tracking.motion import refine_pose  # noqa: E402


def apply_overrides(params: FrontendParams, items: list[str]) -> FrontendParams:
    """FrontendParams with `section.name=value` overrides (value parsed as the field's type)."""
    for kv in items:
        key, _, value = kv.partition("=")
        section, _, name = key.partition(".")
        obj = getattr(params, section)
        old = getattr(obj, name)
        setattr(obj, name, value.lower() in ("1", "true", "yes") if isinstance(old, bool) else type(old)(value))
    return params


def step_scale_classes(view: Path, params: FrontendParams, min_points: int = 30) -> dict[str, dict[str, float]]:
    """Per inlier class of `view`'s tracked frames: mean / median step difference to the full solve (mm) and to the
    ground truth (%), mean points per frame and frames used."""
    seq = clip_views.open_clip(view)
    if seq.ground_truth is None or len(seq.ground_truth.poses) != len(seq):
        raise SystemExit(f"{view}: needs ground truth for every frame")
    gt, cam = seq.ground_truth.poses, seq.camera
    vo = StereoOdometry(cam, params)
    far_z = params.stereo.far_baselines * cam.baseline
    rows: dict[str, list[tuple[float, float, int]]] = {}
    try:
        for i in tqdm(range(len(seq)), desc=view.name, unit="frame", file=sys.stderr, leave=False):
            fr = seq[i]
            prev = vo.log.keyframes[-1] if vo.log.keyframes else None
            t = vo.tracker.track(i, fr.left, fr.right, vo.mapping.local_map(), None)
            if t.status == "ok" and prev is not None and i >= 2:
                pts, ids, fi = vo.points, t.inlier_ids, t.inlier_feat
                meas = np.column_stack([t.features.uv[fi], t.depth.u_right[fi]])
                stereo = t.depth.valid[fi] & ~t.depth.far[fi]
                sigma = params.motion.pixel_sigma * vo.tracker.scales[t.features.octave[fi]]
                cov = pts.covariance(ids)
                Tc = se3_inverse(t.pose)
                z = pts.pos[ids] @ Tc[2, :3] + Tc[2, 3]
                octave = t.features.octave[fi]
                classes = {"all": np.ones(len(ids), bool), "near (z < far)": z < far_z, "far (z >= far)": z >= far_z,
                           "far, octave 0": (z >= far_z) & (octave == 0), "far, octave >= 1": (z >= far_z) & (octave >= 1),
                           "octave 0": octave == 0, "octave >= 1": octave >= 1}
                step_gt = np.linalg.norm((np.linalg.inv(gt[prev.frame_index]) @ gt[i])[:3, 3])
                base = None
                for name, m in classes.items():
                    if m.sum() < min_points:
                        continue
                    est = refine_pose(t.pose, pts.pos[ids][m], meas[m], stereo[m], sigma[m],
                                      params.stereo.disparity_sigma_px, cam, params.motion, cov[m])
                    step = np.linalg.norm((se3_inverse(prev.pose) @ est.pose)[:3, 3])
                    base = step if name == "all" else base
                    rows.setdefault(name, []).append(((step - base) * 1e3, (step / step_gt - 1) * 100, int(m.sum())))
            res = vo.mapping.process(t)
            vo.tracker.follow(res.motion)
    finally:
        vo.close()
    out = {}
    for name, r in rows.items():
        a = np.array(r)
        out[name] = {"vs_full_mm_mean": float(a[:, 0].mean()), "vs_full_mm_median": float(np.median(a[:, 0])),
                     "vs_gt_pct_mean": float(a[:, 1].mean()), "vs_gt_pct_median": float(np.median(a[:, 1])),
                     "points": float(a[:, 2].mean()), "frames": len(a)}
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the per-class step table of each view; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("views", nargs="+", type=Path, help="clip or view folders with ground truth")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.NAME=VALUE",
                    help="override a FrontendParams field, e.g. stereo.far_baselines=60 (repeatable)")
    args = ap.parse_args(argv)
    for view in args.views:
        res = step_scale_classes(view, apply_overrides(FrontendParams(), args.set))
        print(f"\n{view}")
        print("| inliers | points/frame | frames | step - full solve, mean / median (mm) | step vs GT, mean / median (%) |")
        print("|---|---|---|---|---|")
        for name, r in res.items():
            print(f"| {name} | {r['points']:.0f} | {r['frames']} | {r['vs_full_mm_mean']:+.1f} / "
                  f"{r['vs_full_mm_median']:+.1f} | {r['vs_gt_pct_mean']:+.3f} / {r['vs_gt_pct_median']:+.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
