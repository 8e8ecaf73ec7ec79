#!/usr/bin/env python3
"""Where the map places its points in depth, against exact truth: at creation, after fusion, after the BA.

    python scripts/bench_map_depth.py [--frames 80] [--noise 2 --blur 0.8] [--step 1] [--set section.name=value ...]

Renders the synthetic city block (vslam.simulation, as scripts/bench_stereo.py does) with a KITTI-like rig and
drives `StereoOdometry` (defaults, or --set overrides) over every --step-th frame. Each map point's truth is the
renderer's z-depth at the pixel it was made from in its creation keyframe (points on depth edges left out); its
placed depth is its current position in that keyframe's current (estimated) camera frame, so pose errors do not
enter. Printed per band of true depth (far_baselines x b = 21.6 m): points, mean placed / true depth - 1 (%), the
mean inverse-depth error in disparity units (px) and the regression factor lambda = sum(rho rho^) / sum(rho^2) of
the true on the placed inverse depth: the factor by which a pure forward step solved on those points with the true
bearings comes out (errors in variables: lambda < 1 when the placed inverse depths are noisy about the truth).
Stages: "created" (the keyframe's own stereo, debiased, before any fusion or BA), "1 view, after BA", ">= 2 views"
(fused and adjusted), and every point at the end of the run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_stereo  # noqa: E402
from bench_step_scale import apply_overrides  # noqa: E402

from vslam.geometry.se3 import se3_inverse  # noqa: E402
from vslam.odometry import StereoOdometry  # noqa: E402
from vslam.params import FrontendParams  # noqa: E402
from vslam.tracking import tracker as tracker_module  # noqa: E402
from vslam.tracking.stereo_matching import depth_from_disparity  # noqa: E402


def add_disparity_noise(sigma_px: float, seed: int = 0) -> None:
    """Make the tracker's stereo matching add Gaussian noise of sigma_px px to every disparity it measures (the
    renders' own noise is 0.07-0.11 px, real rigs' 0.2-0.3 px): the noise-driven mechanisms at real strength,
    against exact truth. Disparities pushed below stereo.min_disparity_px lose their depth, as a real one would."""
    rng = np.random.default_rng(seed)
    inner = tracker_module.match_stereo

    def noisy(feats, right_feats, left, right, camera, params, scales):
        dep = inner(feats, right_feats, left, right, camera, params, scales)
        d = dep.disparity + rng.normal(0.0, sigma_px, len(dep.disparity))
        ok = np.isfinite(d) & (d >= params.min_disparity_px)
        u_l = dep.u_right + dep.disparity
        return depth_from_disparity(np.where(ok, u_l - d, np.nan), np.where(ok, d, np.nan), camera, params)

    tracker_module.match_stereo = noisy


def creation_truth(frame: bench_stereo.Frame, uv: np.ndarray, bf: float, edge_px: float = 0.5) -> np.ndarray:
    """True z-depth (m) at level-0 pixels uv (N, 2) from the frame's depth map (nearest pixel, inf = sky); nan
    where the true disparity (bf / z px) varies by more than edge_px over the 5x5 patch (a depth edge)."""
    h, w = frame.depth.shape
    u = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    dmap = np.where(np.isfinite(frame.depth), 1.0 / frame.depth, 0.0)  # inverse depth, 1/m
    rng = bench_stereo.patch_range(dmap, u, v, 2)
    z = frame.depth[v, u].astype(np.float64)
    return np.where((bf * rng < edge_px) & np.isfinite(z), z, np.nan)


def render_long_block(cam, seed: int, half_x: float, loop_frames: int, n: int, noise: float, blur: float,
                      cache: str) -> list[bench_stereo.Frame]:
    """The first n frames of a loop around a city block of half length half_x m (loop_frames frames a loop; 0:
    about 1 m a frame), rendered with the renderer's noise and blur (npz cache in `cache`)."""
    from vslam.simulation import CityBlockLayout, build_city_block, drive_loop, render_stereo

    layout = CityBlockLayout(inner_half_x=half_x)
    ox, oy = layout.lane_half
    loop_frames = loop_frames or int(round(4 * (ox + oy)))
    scene = build_city_block(seed, layout)
    _, poses = drive_loop(layout, loop_frames)
    out = []
    for i in range(n):
        path = Path(cache) / f"long_{half_x}_{seed}_{loop_frames}_{i}_{noise}_{blur}.npz" if cache else None
        if path is not None and path.exists():
            z = np.load(path)
            out.append(bench_stereo.Frame(z["left"], z["right"], z["depth"], poses[i]))
            continue
        rng = np.random.default_rng([seed, i])
        left, right, view = render_stereo(scene, cam, poses[i], noise, rng, 1, blur_sigma=blur)
        out.append(bench_stereo.Frame(left, right, view.depth, poses[i]))
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, left=left, right=right, depth=view.depth)
    return out


def band_rows(z_true: np.ndarray, z_placed: np.ndarray, bf: float, edges: list[float],
              gross_px: float = 2.0) -> list[dict]:
    """Per true-depth band [edges[k], edges[k+1]) m, disparity errors beyond gross_px px left out: points, mean
    placed / true - 1 (%), mean disparity error bf (1/z^ - 1/z) (px) and the regression factor
    sum(rho rho^) / sum(rho^2)."""
    out = []
    ok = np.isfinite(z_true) & np.isfinite(z_placed) & (z_placed > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok &= np.abs(bf / z_placed - bf / z_true) < gross_px  # mismatches left out, as bench_stereo's stats do
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = ok & (z_true >= lo) & (z_true < hi)
        if m.sum() < 10:
            out.append({"band": f"{lo:g}-{hi:g} m", "n": int(m.sum())})
            continue
        rho, rho_hat = 1.0 / z_true[m], 1.0 / z_placed[m]
        out.append({"band": f"{lo:g}-{hi:g} m", "n": int(m.sum()),
                    "depth_pct": float(np.mean(z_placed[m] / z_true[m] - 1.0) * 100),
                    "disp_err_px": float(np.mean(bf * (rho_hat - rho))),
                    "lambda": float(np.sum(rho * rho_hat) / np.sum(rho_hat * rho_hat))})
    return out


def run(frames: list[bench_stereo.Frame], cam, params: FrontendParams, step: int = 1) -> dict[str, list[dict]]:
    """Drive the odometry over every step-th frame; returns the band rows of each stage."""
    vo = StereoOdometry(cam, params)
    truth: dict[int, tuple[int, float]] = {}  # point id -> (creation keyframe id, true z there)
    stages: dict[str, tuple[list, list]] = {"created": ([], []), "1 view, after BA": ([], []),
                                            ">= 2 views, after BA": ([], [])}
    pts = vo.points
    use = list(range(0, len(frames), step))
    try:
        for k, i in enumerate(tqdm(use, desc="frames", unit="frame", file=sys.stderr)):
            n_before = pts.n
            kf_before = len(vo.log.keyframes)
            vo.process(k, frames[i].left, frames[i].right)
            if len(vo.log.keyframes) == kf_before:
                continue
            kf = vo.log.keyframes[-1]
            remap = vo.mapping.last_remap  # the map was compacted at this keyframe: point ids renumbered
            if remap is not None:
                truth = {int(remap[p]): v for p, v in truth.items() if p < len(remap) and remap[p] >= 0}
                n_before = int(remap[:n_before].max(initial=-1)) + 1
            # New points: the keyframe's features that got ids beyond the old count.
            new_f = np.flatnonzero(kf.point_ids >= n_before)
            z_true = creation_truth(frames[i], kf.features.uv[new_f], cam.bf)
            Tc = se3_inverse(kf.pose)
            ids = kf.point_ids[new_f]
            z_pl = (pts.pos[ids] @ Tc[:3, :3].T + Tc[:3, 3])[:, 2]
            stages["created"][0].append(z_true)
            stages["created"][1].append(z_pl)
            for p, z in zip(ids, z_true):
                truth[int(p)] = (kf.id, float(z))
            # Points created ba_keyframes keyframes ago have left the BA window: their placed depth now.
            old = kf.id - max(1, params.map.ba_keyframes)
            if old >= 0:
                _snapshot(vo, truth, old, stages)
    finally:
        vo.close()
    out = {name: band_rows(np.concatenate(a) if a else np.zeros(0), np.concatenate(b) if b else np.zeros(0),
                           cam.bf, EDGES) for name, (a, b) in stages.items()}
    za, zb = _all_points(vo, truth)
    out["every point at the end"] = band_rows(za, zb, cam.bf, EDGES)
    return out


EDGES = [5.0, 10.0, 21.6, 43.2, 86.4, 1e9]


def _snapshot(vo: StereoOdometry, truth: dict, kf_id: int, stages: dict) -> None:
    """Add the points made at keyframe kf_id (still alive) to the '1 view' / '>= 2 views' stages."""
    pts, kf = vo.points, vo.log.keyframes[kf_id]
    ids = np.array([p for p, (k, _) in truth.items() if k == kf_id and p < pts.n and pts.alive[p]], np.int64)
    if len(ids) == 0:
        return
    Tc = se3_inverse(kf.pose)
    z_pl = (pts.pos[ids] @ Tc[:3, :3].T + Tc[:3, 3])[:, 2]
    z_true = np.array([truth[int(p)][1] for p in ids])
    one = pts.n_obs[ids] <= 1
    for name, m in (("1 view, after BA", one), (">= 2 views, after BA", ~one)):
        stages[name][0].append(z_true[m])
        stages[name][1].append(z_pl[m])


def _all_points(vo: StereoOdometry, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """True and placed creation-keyframe depths (m) of every live point with a truth."""
    pts = vo.points
    zt, zp = [], []
    for p, (k, z) in truth.items():
        if p < pts.n and pts.alive[p]:
            Tc = se3_inverse(vo.log.keyframes[k].pose)
            zt.append(z)
            zp.append((Tc[:3, :3] @ pts.pos[p] + Tc[:3, 3])[2])
    return np.array(zt), np.array(zp)


def print_rows(rows: dict[str, list[dict]]) -> None:
    """Markdown table of the stages' band rows."""
    print("| stage | band (true depth) | points | placed / true depth - 1 (%) | disparity error (px) | lambda |")
    print("|---|---|---|---|---|---|")
    for name, rs in rows.items():
        for r in rs:
            if "lambda" not in r:
                continue
            print(f"| {name} | {r['band']} | {r['n']} | {r['depth_pct']:+.2f} | {r['disp_err_px']:+.4f} | "
                  f"{r['lambda']:.4f} |")


def main(argv: list[str] | None = None) -> int:
    """Render, drive, print; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=80, help="frames rendered")
    ap.add_argument("--step", type=int, default=1, help="drive every n-th rendered frame")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--block-half-x", type=float, default=60.0,
                    help="half length (m) of the city block: 60 gives streets with facades 20-140 m ahead")
    ap.add_argument("--loop-frames", type=int, default=0, help="frames for one loop (0: about 1 m a frame)")
    ap.add_argument("--noise", type=float, default=2.0)
    ap.add_argument("--blur", type=float, default=0.8)
    ap.add_argument("--cache", default="/tmp/vslam_render_cache", help="folder keeping rendered frames (npz)")
    ap.add_argument("--disparity-noise", type=float, default=0.0, metavar="PX",
                    help="add Gaussian noise of this sigma to every measured disparity (real rigs: 0.2-0.3 px)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.NAME=VALUE")
    a = ap.parse_args(argv)
    cam = bench_stereo.rig("kitti")
    frames = render_long_block(cam, a.seed, a.block_half_x, a.loop_frames, a.frames, a.noise, a.blur, a.cache)
    params = apply_overrides(FrontendParams(), a.set)
    if a.disparity_noise > 0:
        add_disparity_noise(a.disparity_noise)
    print_rows(run(frames, cam, params, a.step))
    return 0


if __name__ == "__main__":
    sys.exit(main())
