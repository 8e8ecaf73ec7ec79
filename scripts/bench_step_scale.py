#!/usr/bin/env python
"""Which map points set the scale of each tracked step? Every tracked frame re-solved on classes of its inliers.

    .venv/bin/python scripts/bench_step_scale.py VIEW [VIEW ...] [--set section.name=value ...]
    .venv/bin/python scripts/bench_step_scale.py --stages [--gt FILE] [--right-scale C] [--json OUT] VIEW [VIEW ...]

VIEW is a clip with ground truth, e.g. a view made by scripts/clip_views.py (every 3rd frame of KITTI raw 0001 under
bench_suite.py's work dir). `StereoOdometry` (defaults, or --set overrides of FrontendParams fields) runs over it;
after each frame's tracking, before local mapping, the motion-only refinement is solved again from the tracked pose
on classes of that frame's inliers (map-point depth in the frame below / beyond far_baselines, current ORB octave 0 /
>= 1), and the step from the previous keyframe is compared with the full solve (mm) and with the ground truth's step
(%). Printed per class: mean and median over the frames with >= 30 points in the class, and points per frame.
--stages: the step of every keyframe from the previous one as tracked, after local mapping and at the end (after
every BA), each summed and divided by the ground truth's (where the scale error enters: tracking or mapping), and
more classes: depth bands, observations, age, octave against the creation octave, and each class's points re-made
from the previous keyframe's raw stereo (fx b / d: what the map's fusion, debias and BA did to them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clip_views  # noqa: E402

from vslam.geometry.se3 import se3_inverse  # noqa: E402
from vslam.odometry import StereoOdometry  # noqa: E402
from vslam.params import FrontendParams  # noqa: E402
from vslam.tracking.association import project_points  # noqa: E402
from vslam.tracking.motion import refine_pose  # noqa: E402


TABLE_HEADER = ("| inliers | points/frame | frames | step - full solve, mean / median (mm) | "
                "step vs GT, mean / median (%) |")


def inlier_measurements(t, vo: StereoOdometry, params: FrontendParams) -> tuple[np.ndarray, ...]:
    """The tracked frame t's inlier observations as refine_pose takes them: measurements (M, 3) px (u_l, v, u_r),
    stereo flags (M,), keypoint sigmas (M,) px, the map points' covariances (M, 3, 3) m^2, their camera-frame
    positions at t's pose (M, 3) m, and the features' octaves (M,)."""
    pts, ids, fi = vo.points, t.inlier_ids, t.inlier_feat
    meas = np.column_stack([t.features.uv[fi], t.depth.u_right[fi]])
    sigma = params.motion.pixel_sigma * vo.tracker.scales[t.features.octave[fi]]
    Tc = se3_inverse(t.pose)
    pc = pts.pos[ids] @ Tc[:3, :3].T + Tc[:3, 3]
    # As the tracker takes it: far by the measured disparity, or by the point's depth (stereo.far_by_point_depth).
    far = pc[:, 2] > params.stereo.far_baselines * vo.tracker.camera.baseline if params.stereo.far_by_point_depth \
        else t.depth.far[fi]
    stereo = t.depth.valid[fi] & ~far
    return meas, stereo, sigma, pts.covariance(ids), pc, t.features.octave[fi]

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
                pts, ids = vo.points, t.inlier_ids
                meas, stereo, sigma, cov, pc, octave = inlier_measurements(t, vo, params)
                z = pc[:, 2]
                classes = {"all": np.ones(len(ids), bool), "near (z < far)": z < far_z, "far (z >= far)": z >= far_z,
                           "far, octave 0": (z >= far_z) & (octave == 0),
                           "far, octave >= 1": (z >= far_z) & (octave >= 1),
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


def _step(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Translation norm (m) of the relative motion T_a^-1 T_b."""
    return float(np.linalg.norm((se3_inverse(T_a) @ T_b)[:3, 3]))


def _fresh_points(kf, ids: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray]:
    """World positions of map points `ids` re-made from keyframe `kf`'s own stereo measurement alone (fx b / d,
    no debias, no fusion, no BA; (M, 3) m) and which of them it measured with a disparity (M,)."""
    o = kf.observations()
    where = {int(p): k for k, p in enumerate(o.point_ids)}
    k = np.array([where.get(int(i), -1) for i in ids])
    has = k >= 0
    kk = np.where(has, k, 0)
    d = o.uv[kk, 0] - o.u_right[kk]
    has &= o.stereo[kk] & np.isfinite(d) & (d > 0.1)
    z = np.where(has, cam.bf / np.where(has, d, 1.0), 1.0)
    p_c = cam.backproject(o.uv[kk].astype(np.float64), z)
    return p_c @ kf.pose[:3, :3].T + kf.pose[:3, 3], has


def rescale_right(image: np.ndarray, c: float, cx: float) -> np.ndarray:
    """The right image resampled (bicubic) so that content at column u appears at u + c (u - cx): a measured
    disparity error of c (u - cx) px (scripts/bench_offset_gt.py --by-disparity) taken out of the rig."""
    h, w = image.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x = (cx + (xs - cx) / (1.0 + c)).astype(np.float32)
    return cv2.remap(image, map_x, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def stage_scales(view: Path, params: FrontendParams, skip: int = 3, min_points: int = 30,
                 gt_file: Path | None = None, right_scale: float = 0.0) -> dict:
    """Stage by stage on `view`: per keyframe step (from the previous keyframe) of the tracker's refined pose, of
    the pose after local mapping (previous BA applied), and of the final keyframe poses, each summed over the
    keyframes after the first `skip` against the ground truth's steps; and the tracked frame re-solved on classes
    of its inliers (depth, observations, age, octave change) and on its inliers' points re-made from the previous
    keyframe's raw stereo alone; `right_scale` c: the right images rescaled by rescale_right first. Returns
    {"stages": {name: ratio}, "classes": {name: {...}}, "per_kf": rows}."""
    seq = clip_views.open_clip(view, gt_file)
    if seq.ground_truth is None or len(seq.ground_truth.poses) != len(seq):
        raise SystemExit(f"{view}: needs ground truth for every frame")
    gt, cam = seq.ground_truth.poses, seq.camera
    vo = StereoOdometry(cam, params)
    far_z = params.stereo.far_baselines * cam.baseline
    log_s = np.log(params.features.scale_factor)
    per_kf, cls = [], {}
    try:
        for i in tqdm(range(len(seq)), desc=view.name, unit="frame", file=sys.stderr, leave=False):
            fr = seq[i]
            prev = vo.log.keyframes[-1] if vo.log.keyframes else None
            prev_pose = prev.pose.copy() if prev is not None else None
            right = fr.right if right_scale == 0.0 else rescale_right(fr.right, right_scale, cam.cx)
            t = vo.tracker.track(i, fr.left, right, vo.mapping.local_map(), None)
            row = None
            if t.status == "ok" and prev is not None:
                pts, ids = vo.points, t.inlier_ids
                meas, stereo, sigma, cov, pc, octave = inlier_measurements(t, vo, params)
                z, dist = pc[:, 2], np.linalg.norm(pc, axis=1)
                # The octave the point is predicted at from its reference (creation) octave and distance.
                pred = pts.octave[ids] + np.log(pts.ref_distance[ids] / np.maximum(dist, 1e-6)) / log_s
                dz = octave - np.round(pred).astype(int)
                gain = octave - pts.octave[ids]
                nobs, age = pts.n_obs[ids], prev.id - pts.first_kf[ids]
                step_gt = _step(gt[prev.frame_index], gt[i])
                classes = {
                    "all": np.ones(len(ids), bool),
                    "z < 10 m": z < 10, "z >= 10 m": z >= 10, "10 <= z < far": (z >= 10) & (z < far_z),
                    "far <= z < 2 far": (z >= far_z) & (z < 2 * far_z), "z >= 2 far": z >= 2 * far_z,
                    "far, octave 0": (z >= far_z) & (octave == 0), "far, octave >= 1": (z >= far_z) & (octave >= 1),
                    "near, octave 0": (z < far_z) & (octave == 0), "near, octave >= 1": (z < far_z) & (octave >= 1),
                    "observed by 1 kf": nobs <= 1, "by 2 kf": nobs == 2, "by >= 3 kf": nobs >= 3,
                    "made at the previous kf": age == 0, "made earlier": age > 0,
                    "octave = creation octave": gain == 0, "octave > creation octave": gain > 0,
                    "octave < creation octave": gain < 0,
                    "octave = predicted": dz == 0, "octave != predicted": dz != 0,
                }
                fresh, has = _fresh_points(prev, ids, cam)
                base = None
                for name, m in classes.items():
                    for variant in ("map", "fresh", "map, same"):
                        mm = m if variant == "map" else (m & has)
                        if mm.sum() < min_points:
                            continue
                        P = fresh if variant == "fresh" else pts.pos[ids]
                        est = refine_pose(t.pose, P[mm], meas[mm], stereo[mm], sigma[mm],
                                          params.stereo.disparity_sigma_px, cam, params.motion,
                                          None if variant == "fresh" else cov[mm])
                        step = _step(prev_pose, est.pose)
                        if name == "all" and variant == "map":
                            base = step
                        key = {"map": name, "fresh": name + " [prev kf's raw stereo]",
                               "map, same": name + " [map, the raw-stereo points]"}[variant]
                        cls.setdefault(key, []).append(((step - base) * 1e3, (step / step_gt - 1) * 100,
                                                        int(mm.sum())))
                row = {"frame": i, "prev_frame": prev.frame_index, "gt": step_gt, "tracked": _step(prev_pose, t.pose),
                       "inliers": len(ids), "near_10m": int((z < 10).sum()), "near_far": int((z < far_z).sum())}
            res = vo.mapping.process(t)
            vo.tracker.follow(res.motion)
            if row is not None and len(vo.log.keyframes) >= 2:
                kfs = vo.log.keyframes
                row["mapped"] = _step(kfs[-2].pose, res.pose) if res.is_keyframe else float("nan")
                row["kf"] = res.is_keyframe
                per_kf.append(row)
    finally:
        vo.close()
    kf_pose = {kf.frame_index: kf.pose for kf in vo.log.keyframes}
    for r in per_kf:
        r["final"] = _step(kf_pose[r["prev_frame"]], kf_pose[r["frame"]]) if r["frame"] in kf_pose else float("nan")
    use = [r for r in per_kf[skip:] if r["kf"] and r["frame"] in kf_pose]
    stages = {k: float(sum(r[k] for r in use) / sum(r["gt"] for r in use)) for k in ("tracked", "mapped", "final")}
    stages["keyframes"] = len(use)
    stages["inliers"] = float(np.mean([r["inliers"] for r in use]))
    stages["near_10m"] = float(np.mean([r["near_10m"] for r in use]))
    stages["near_far"] = float(np.mean([r["near_far"] for r in use]))
    out = {}
    for name, r in cls.items():
        a = np.array(r)
        out[name] = {"vs_full_mm_mean": float(a[:, 0].mean()), "vs_full_mm_median": float(np.median(a[:, 0])),
                     "vs_gt_pct_mean": float(a[:, 1].mean()), "vs_gt_pct_median": float(np.median(a[:, 1])),
                     "points": float(a[:, 2].mean()), "frames": len(a)}
    return {"stages": stages, "classes": out, "per_kf": per_kf}


def _rotation_mdeg(T: np.ndarray) -> float:
    """Rotation angle (millidegrees) of a 4x4 pose."""
    c = np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)) * 1e3)


def _step_error(T_a: np.ndarray, T_b: np.ndarray, R_a: np.ndarray, R_b: np.ndarray) -> tuple[float, float, float]:
    """Step T_a^-1 T_b against the reference step R_a^-1 R_b: length difference (mm), the translation error
    across the reference's direction (mm) and the rotation error (mdeg)."""
    s, r = se3_inverse(T_a) @ T_b, se3_inverse(R_a) @ R_b
    ts, tr = s[:3, 3], r[:3, 3]
    n = np.linalg.norm(tr)
    along = float((np.linalg.norm(ts) - n) * 1e3)
    across = float(np.linalg.norm(ts - tr * (ts @ tr) / max(n * n, 1e-12)) * 1e3)
    return along, across, _rotation_mdeg(se3_inverse(r) @ s)


def reference_poses(view: Path, ref_file: Path, n: int) -> np.ndarray:
    """Poses T_w_c (n, 4, 4) of a reference trajectory (KITTI file of a run on the view's source clip, e.g. the
    every-frame run) at the view's frames (view.json's "frames"; the file's first n rows when there is none),
    re-based on the view's first frame: a ground-truth-free yardstick for a sub-sampled view."""
    a = np.loadtxt(ref_file).reshape(-1, 3, 4)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3] = a
    meta = view / "view.json"
    frames = np.arange(n)
    if meta.is_file():
        import json
        frames = np.asarray(json.loads(meta.read_text())["frames"])
    if len(frames) != n or frames.max() >= len(T):
        raise SystemExit(f"{ref_file}: {len(T)} poses do not cover the view's {n} frames")
    T = T[frames]
    return np.linalg.inv(T[0]) @ T


def per_frame(view: Path, params: FrontendParams, gt_file: Path | None = None, ref_file: Path | None = None,
              min_points: int = 15) -> dict:
    """Frame by frame on `view`: the motion model's prediction, the tracked step and the final step (after every
    BA; keyframes only), each from the previous frame against the ground truth's step (and a reference trajectory's,
    `ref_file`): length error and across-track error (mm), rotation error (mdeg); the matches, inliers by depth band
    (z < 10 m, 10 m - far, far - 2 far, >= 2 far), the search that found them, the local map's size, the keyframe
    decision and the step re-solved on near (z < far) and on far inliers alone. Returns {"rows": [...],
    "summary": {...}}."""
    seq = clip_views.open_clip(view, gt_file)
    if seq.ground_truth is None or len(seq.ground_truth.poses) != len(seq):
        raise SystemExit(f"{view}: needs ground truth for every frame")
    gt, cam = seq.ground_truth.poses, seq.camera
    gt = np.linalg.inv(gt[0]) @ gt
    ref = None if ref_file is None else reference_poses(view, ref_file, len(seq))
    vo = StereoOdometry(cam, params)
    far_z = params.stereo.far_baselines * cam.baseline
    rows: list[dict] = []
    prev_pose = None
    try:
        for i in tqdm(range(len(seq)), desc=view.name, unit="frame", file=sys.stderr, leave=False):
            fr = seq[i]
            lm = vo.mapping.local_map()
            T_pred = vo.tracker.pose @ vo.tracker.velocity
            t = vo.tracker.track(i, fr.left, fr.right, lm, None)
            row: dict = {"frame": i, "status": t.status, "search": t.search, "matches": int(t.n_matches),
                         "inliers": int(t.n_inliers), "local_map": int(len(lm.ids))}
            if t.status == "ok" and prev_pose is not None:
                pts_all = vo.points
                meas, stereo, sigma, cov, pc, octave = inlier_measurements(t, vo, params)
                z = pc[:, 2]
                bands = {"z<10": z < 10, "10-far": (z >= 10) & (z < far_z), "far-2far": (z >= far_z) & (z < 2 * far_z),
                         ">=2far": z >= 2 * far_z}
                row.update({k: int(m.sum()) for k, m in bands.items()})
                # The local map at the tracked pose: points in view by depth band (how many of them tracking found).
                fp = params.features
                proj = project_points(pts_all.pos[lm.ids], t.pose, cam, pts_all.ref_distance[lm.ids],
                                      pts_all.octave[lm.ids], fp.scale_factor, fp.n_levels)
                Tc = se3_inverse(t.pose)
                zv = (pts_all.pos[lm.ids] @ Tc[:3, :3].T + Tc[:3, 3])[proj.in_view, 2]
                row.update({"in_view_" + k: int(m.sum()) for k, m in (
                    ("z<10", zv < 10), ("10-far", (zv >= 10) & (zv < far_z)),
                    ("far-2far", (zv >= far_z) & (zv < 2 * far_z)), (">=2far", zv >= 2 * far_z))})
                for key, T in (("pred", T_pred), ("tracked", t.pose)):
                    row[key + "_gt"] = _step_error(prev_pose, T, gt[i - 1], gt[i])
                    if ref is not None:
                        row[key + "_ref"] = _step_error(prev_pose, T, ref[i - 1], ref[i])
                pts, ids = vo.points, t.inlier_ids
                for name, m in (("near", z < far_z), ("far", z >= far_z)):
                    if m.sum() < min_points:
                        continue
                    est = refine_pose(t.pose, pts.pos[ids][m], meas[m], stereo[m], sigma[m],
                                      params.stereo.disparity_sigma_px, cam, params.motion, cov[m])
                    row[name + "_only_gt"] = _step_error(prev_pose, est.pose, gt[i - 1], gt[i])
                    if ref is not None:
                        row[name + "_only_ref"] = _step_error(prev_pose, est.pose, ref[i - 1], ref[i])
            res = vo.mapping.process(t)
            vo.tracker.follow(res.motion)
            row["keyframe"] = bool(res.is_keyframe)
            prev_pose = res.pose.copy()
            rows.append(row)
    finally:
        vo.close()
    kf_pose = {kf.frame_index: kf.pose for kf in vo.log.keyframes}
    for r in rows[1:]:
        i = r["frame"]
        if i in kf_pose and i - 1 in kf_pose:
            r["final_gt"] = _step_error(kf_pose[i - 1], kf_pose[i], gt[i - 1], gt[i])
            if ref is not None:
                r["final_ref"] = _step_error(kf_pose[i - 1], kf_pose[i], ref[i - 1], ref[i])
    summary: dict = {"frames": len(rows), "keyframes": len(kf_pose)}
    for k in ("z<10", "10-far", "far-2far", ">=2far"):
        have = [r for r in rows if k in r]
        if have:
            summary["band " + k] = {"inliers": float(np.mean([r[k] for r in have])),
                                    "in_view": float(np.mean([r["in_view_" + k] for r in have]))}
    for key in ("pred", "tracked", "final", "near_only", "far_only"):
        for against in ("gt", "ref"):
            vals = np.array([r[f"{key}_{against}"] for r in rows if f"{key}_{against}" in r])
            if len(vals):
                summary[f"{key}_{against}"] = {"frames": len(vals), "along_mean_mm": float(vals[:, 0].mean()),
                                               "along_rms_mm": float(np.sqrt((vals[:, 0] ** 2).mean())),
                                               "across_rms_mm": float(np.sqrt((vals[:, 1] ** 2).mean())),
                                               "rot_rms_mdeg": float(np.sqrt((vals[:, 2] ** 2).mean()))}
    return {"rows": rows, "summary": summary}


def print_per_frame(view: Path, res: dict) -> None:
    """The per-frame table of per_frame and its summary."""
    against = "ref" if any("tracked_ref" in r for r in res["rows"]) else "gt"
    name = "reference" if against == "ref" else "ground truth"
    print(f"\n{view}: per frame, steps from the previous frame against the {name}"
          " (length error mm / across mm / rotation mdeg)")
    print("| frame | search | matches | inliers | z<10 / 10-far / far-2far / >=2far | kf | predicted | tracked | "
          "final | near only | far only | tracked vs GT |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    f = lambda e: "–" if e is None else f"{e[0]:+.0f} / {e[1]:.0f} / {e[2]:.0f}"  # noqa: E731
    for r in res["rows"][1:]:
        b = " / ".join(str(r.get(k, "–")) for k in ("z<10", "10-far", "far-2far", ">=2far"))
        kf = "y" if r["keyframe"] else ""
        print(f"| {r['frame']} | {r['search']} | {r['matches']} | {r['inliers']} | {b} | {kf} | "
              + " | ".join(f(r.get(f"{k}_{against}")) for k in ("pred", "tracked", "final", "near_only", "far_only"))
              + f" | {f(r.get('tracked_gt'))} |")
    print("summary (mean / RMS length error mm, RMS across mm, RMS rotation mdeg):")
    for k, v in res["summary"].items():
        if k.startswith("band "):
            print(f"  {k}: {v['inliers']:.0f} inliers of {v['in_view']:.0f} local-map points in view a frame")
        elif isinstance(v, dict):
            print(f"  {k}: {v['frames']} frames, {v['along_mean_mm']:+.1f} / {v['along_rms_mm']:.1f}, "
                  f"{v['across_rms_mm']:.1f}, {v['rot_rms_mdeg']:.1f}")


def main(argv: list[str] | None = None) -> int:
    """Print the per-class step table of each view; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("views", nargs="+", type=Path, help="clip or view folders with ground truth")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.NAME=VALUE",
                    help="override a FrontendParams field, e.g. stereo.far_baselines=60 (repeatable)")
    ap.add_argument("--stages", action="store_true",
                    help="stage by stage: tracked / mapped / final keyframe steps against the ground truth, and "
                         "more inlier classes (observations, age, octave change, the previous keyframe's raw stereo)")
    ap.add_argument("--gt", type=Path, help="with --stages: ground-truth file for views that carry none")
    ap.add_argument("--right-scale", type=float, default=0.0, metavar="C",
                    help="with --stages: rescale the right images so that column u moves by C (u - cx) px first")
    ap.add_argument("--json", type=Path, help="with --stages / --per-frame: also write the results here")
    ap.add_argument("--per-frame", action="store_true",
                    help="frame by frame: predicted, tracked and final steps against the ground truth (and --ref), "
                         "inliers by depth band, the search, keyframes, the step from near / far inliers alone")
    ap.add_argument("--ref", type=Path, help="with --per-frame: KITTI poses of a run on the view's source clip "
                                             "(e.g. every frame), compared at the view's frames")
    args = ap.parse_args(argv)
    if args.per_frame:
        results = {}
        for view in args.views:
            res = per_frame(view, apply_overrides(FrontendParams(), args.set), args.gt, args.ref)
            results[str(view)] = res
            print_per_frame(view, res)
        if args.json:
            import json
            args.json.write_text(json.dumps(results, indent=1))
        return 0
    if args.stages:
        results = {}
        for view in args.views:
            res = stage_scales(view, apply_overrides(FrontendParams(), args.set), gt_file=args.gt,
                               right_scale=args.right_scale)
            results[str(view)] = res
            st = res["stages"]
            print(f"\n{view}: step sum / ground truth over {st['keyframes']} keyframes: tracked {st['tracked']:.5f}, "
                  f"after local mapping {st['mapped']:.5f}, final {st['final']:.5f}; "
                  f"inliers a frame {st['inliers']:.0f}, "
                  f"of them nearer than 10 m {st['near_10m']:.0f}, nearer than far_baselines {st['near_far']:.0f}")
            print(TABLE_HEADER)
            print("|---|---|---|---|---|")
            for name, r in res["classes"].items():
                print(f"| {name} | {r['points']:.0f} | {r['frames']} | {r['vs_full_mm_mean']:+.1f} / "
                      f"{r['vs_full_mm_median']:+.1f} | {r['vs_gt_pct_mean']:+.3f} / {r['vs_gt_pct_median']:+.3f} |")
        if args.json:
            import json
            args.json.write_text(json.dumps(results, indent=1))
        return 0
    for view in args.views:
        res = step_scale_classes(view, apply_overrides(FrontendParams(), args.set))
        print(f"\n{view}")
        print(TABLE_HEADER)
        print("|---|---|---|---|---|")
        for name, r in res.items():
            print(f"| {name} | {r['points']:.0f} | {r['frames']} | {r['vs_full_mm_mean']:+.1f} / "
                  f"{r['vs_full_mm_median']:+.1f} | {r['vs_gt_pct_mean']:+.3f} / {r['vs_gt_pct_median']:+.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
