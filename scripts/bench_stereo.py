#!/usr/bin/env python3
"""Where metric scale is lost, stage by stage, on rendered stereo sequences with exact depth and poses.

    python scripts/bench_stereo.py [--frames 60] [--noise 2 --blur 0.8 --vignetting 0.3] [--size kitti|sample]

Renders the synthetic city block (vslam.simulation) along its loop with a KITTI-like rig and prints:
  1. disparity error (measured - true, px) of match_stereo per ORB level, per true-disparity range, and on
     slanted / fronto-parallel / occluding-edge patches (truth: the renderer's z-depth at the patch centre);
  2. keypoint position error (px): stereo (right keypoint - true right position) and temporal (keypoint in
     frame k+1 - the projection of frame k's keypoint with true depth and pose), per octave, with the slope of
     the error against u - cx (a scale error of the level-0 positions, per mille);
  3. translation scale |t_est| / |t_true| between frames after PnP RANSAC, after the motion-only refinement and
     after the windowed BA (keyframe to keyframe), and over the whole run; StereoOdometry with its defaults;
  4. the disparity-offset estimator's window readings (px).
The reference of every ratio is the renderer's truth, measured in the same run.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vslam.tracking import tracker as odometry_module  # where tracking calls pnp_ransac and refine_pose
from vslam.tracking.features import Features, OrbExtractor
from vslam.odometry import StereoOdometry
from vslam.params import FeatureParams, FrontendParams, StereoParams
from vslam.tracking.block_stereo import coarse_disparity, match_stereo_block
from vslam.tracking.stereo_matching import match_stereo
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse
from vslam.simulation import build_city_block, drive_loop, render_stereo

BASELINE_M = 0.54


def rig(size: str) -> StereoCamera:
    """KITTI odometry-like rig (1241 x 376, fx 718.9) or the sample's (640 x 200, fx 384), baseline 0.54 m."""
    if size == "kitti":
        return StereoCamera(718.856, 718.856, 607.1928, 185.2157, BASELINE_M, 1241, 376)
    return StereoCamera(384.0, 384.0, 319.5, 99.5, BASELINE_M, 640, 200)


@dataclass
class Frame:
    """One rendered stereo pair: uint8 images, left z-depth (m, inf = sky) and the true left pose T_s_c."""

    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray
    pose: np.ndarray


def exact_level0_positions(extractor: OrbExtractor, shape: tuple[int, int]) -> None:
    """Proposed features.py change, applied to one extractor: level-0 keypoint positions from OpenCV's actual level
    sizes, x_0 = (x_L + 0.5) W / W_L - 0.5 with W_L = round(W / s^L) (and the same in v), instead of the nominal
    s^L, whose rounding puts level-L positions off by up to (W / W_L - s^L) x_L: 0.1-0.3 % of u and v."""
    h, w = shape
    s = extractor.scales
    fx = w / np.rint(w / s) / s  # actual / nominal scale per level
    fy = h / np.rint(h / s) / s
    plain = extractor.extract

    def extract(image: np.ndarray) -> Features:
        f = plain(image)
        # features.py returns (x_L + 0.5) s^L - 0.5; rescale x_L + 0.5 by the actual level size.
        f.uv[:, 0] = (f.uv[:, 0] + 0.5) * fx[f.octave] - 0.5
        f.uv[:, 1] = (f.uv[:, 1] + 0.5) * fy[f.octave] - 0.5
        return f

    extractor.extract = extract


def render_frames(args: argparse.Namespace, cam: StereoCamera) -> list[Frame]:
    """The rendered sequence: `frames` poses of the loop (one loop driven in loop_frames frames)."""
    scene = build_city_block(args.seed)
    _, poses = drive_loop(scene.layout, args.loop_frames)
    out = []
    for i in range(args.start, args.start + args.frames):
        key = (f"{args.size}_{args.seed}_{args.loop_frames}_{i}_{args.noise}_{args.blur}_{args.vignetting}_"
               f"{args.supersample}.npz")
        path = Path(args.cache) / key if args.cache else None
        if path is not None and path.exists():
            z = np.load(path)
            out.append(Frame(z["left"], z["right"], z["depth"], poses[i]))
            continue
        rng = np.random.default_rng([args.seed, i])
        left, right, view = render_stereo(scene, cam, poses[i], args.noise, rng, args.supersample,
                                          blur_sigma=args.blur, vignetting=args.vignetting)
        out.append(Frame(left, right, view.depth, poses[i]))
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, left=left, right=right, depth=view.depth)
    return out


def true_disparity_map(depth: np.ndarray, cam: StereoCamera) -> np.ndarray:
    """Disparity (px) per pixel from z-depth (0 where sky)."""
    with np.errstate(divide="ignore"):
        return np.where(np.isfinite(depth), cam.bf / depth, 0.0)


def patch_range(dmap: np.ndarray, u: np.ndarray, v: np.ndarray, w: int) -> np.ndarray:
    """Max - min true disparity (px) over the (2w+1)^2 patch centred on integer pixels (u, v)."""
    from scipy.ndimage import maximum_filter, minimum_filter

    size = 2 * w + 1
    rng_map = maximum_filter(dmap, size, mode="nearest") - minimum_filter(dmap, size, mode="nearest")
    return rng_map[v, u]


def disparity_slope(dmap: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """|d disparity / du| (px per px) at integer pixels from central differences of the true disparity map."""
    g = np.zeros_like(dmap)
    g[:, 1:-1] = 0.5 * (dmap[:, 2:] - dmap[:, :-2])
    return np.abs(g[v, u])


def stats(x: np.ndarray) -> str:
    """'n mean median std' of an error sample (px), gross errors (> 2 px) left out."""
    x = x[np.abs(x) < 2.0]
    if len(x) == 0:
        return f"{0:6d}      -        -       -"
    return f"{len(x):6d} {x.mean():+8.4f} {np.median(x):+8.4f} {x.std():7.4f}"


def disparity_table(frames: list[Frame], cam: StereoCamera, ex: OrbExtractor, sp: StereoParams) -> None:
    """Print disparity errors of match_stereo per level, disparity range, slant and occlusion."""
    rec = {k: [] for k in ("oct", "d", "err", "range", "slope")}
    w = sp.subpixel_half_window
    for f in frames:
        fl = ex.extract(f.left)
        if sp.method == "block":
            s = match_stereo_block(fl, coarse_disparity(f.left, f.right, sp), f.left, f.right, cam, sp)
        else:
            s = match_stereo(fl, ex.extract(f.right), f.left, f.right, cam, sp, ex.scales)
        q = np.flatnonzero(s.valid)
        u0 = np.rint(fl.uv[q, 0]).astype(int)
        v0 = np.rint(fl.uv[q, 1]).astype(int)
        dmap = true_disparity_map(f.depth, cam)
        d_true = dmap[v0, u0]
        ok = d_true > 0
        rec["oct"].append(fl.octave[q][ok])
        rec["d"].append(d_true[ok])
        rec["err"].append(s.disparity[q][ok] - d_true[ok])
        rec["range"].append(patch_range(dmap, u0, v0, w)[ok])
        rec["slope"].append(disparity_slope(dmap, u0, v0)[ok])
    r = {k: np.concatenate(v) for k, v in rec.items()}
    # Occluding edge: the patch spans a depth jump (range beyond what a slanted plane gives over the patch).
    edge = r["range"] > np.maximum(1.0, 3.0 * (2 * w) * r["slope"])
    smooth = ~edge
    slanted = smooth & (r["slope"] > 0.02)
    fronto = smooth & (r["slope"] <= 0.02)
    print("\n1. disparity error, measured - true (px), |error| < 2 px; surfaces without a depth jump in the patch")
    print(f"{'subset':28s} {'n':>6s} {'mean':>8s} {'median':>8s} {'std':>7s}")
    print(f"{'all (incl. occluding edges)':28s} {stats(r['err'])}")
    print(f"{'occluding edges':28s} {stats(r['err'][edge])}")
    print(f"{'smooth':28s} {stats(r['err'][smooth])}")
    print(f"{'  fronto-parallel':28s} {stats(r['err'][fronto])}")
    print(f"{'  slanted (|dd/du| > 0.02)':28s} {stats(r['err'][slanted])}")
    for o in range(int(r["oct"].max()) + 1):
        print(f"{'  ORB level %d' % o:28s} {stats(r['err'][smooth & (r['oct'] == o)])}")
    for lo, hi in ((0, 8), (8, 16), (16, 32), (32, 64), (64, 1e9)):
        m = smooth & (r["d"] >= lo) & (r["d"] < hi)
        print(f"{'  disparity %g-%g px' % (lo, hi):28s} {stats(r['err'][m])}")
    frac = r["d"] - np.floor(r["d"])
    lock = [np.mean(r["err"][smooth & (frac >= a) & (frac < a + 0.25) & (np.abs(r["err"]) < 2)])
            for a in (0.0, 0.25, 0.5, 0.75)]
    print("  mean error by fractional part of the true disparity [0-.25, .25-.5, .5-.75, .75-1): "
          + " ".join(f"{x:+.3f}" for x in lock) + "  (pixel locking)")


def keypoint_table(frames: list[Frame], cam: StereoCamera, ex: OrbExtractor, sp: StereoParams) -> None:
    """Print keypoint position errors (stereo and frame to frame) per octave against the renderer's truth."""
    from scipy.spatial import cKDTree

    from vslam.tracking.features import hamming

    print("\n2. keypoint position error (px): detected - true position of the same surface point")
    print(f"{'octave':>6s} {'stereo n':>8s} {'du mean':>8s} | {'k->k+1 n':>8s} {'du mean':>8s} {'dv mean':>8s} "
          f"{'du/(u-cx) ppm':>13s} {'dv/(v-cy) ppm':>13s}")
    feats = [ex.extract(f.left) for f in frames]
    st = {o: [] for o in range(len(ex.scales))}
    tm = {o: [] for o in range(len(ex.scales))}
    for k, f in enumerate(frames):
        fl, fr = feats[k], ex.extract(f.right)
        s = match_stereo(fl, fr, f.left, f.right, cam, sp, ex.scales)
        # Stereo: right keypoint of the descriptor match vs the true right column of the left keypoint's point.
        dmap = true_disparity_map(f.depth, cam)
        u0 = np.clip(np.rint(fl.uv[:, 0]).astype(int), 0, cam.width - 1)
        v0 = np.clip(np.rint(fl.uv[:, 1]).astype(int), 0, cam.height - 1)
        d_true = dmap[v0, u0]
        flat = patch_range(dmap, u0, v0, 3) < 0.5
        tree_r = cKDTree(fr.uv)
        ur_true = fl.uv[:, 0] - d_true
        dist, j = tree_r.query(np.column_stack([ur_true, fl.uv[:, 1]]), distance_upper_bound=3.0)
        ok = np.isfinite(dist) & flat & (d_true > 0)
        jj = np.minimum(j, len(fr) - 1)
        ok &= (fr.octave[jj] == fl.octave) & (hamming(fl.desc, fr.desc[jj]) < 40)
        for o in st:
            st[o].append((fr.uv[jj[ok & (fl.octave == o)], 0] - ur_true[ok & (fl.octave == o)]))
        if k + 1 >= len(frames):
            continue
        # Temporal: back-project with the true depth, move by the true relative pose, project into frame k+1.
        z = f.depth[v0, u0]
        good = flat & np.isfinite(z)
        x = np.column_stack([(fl.uv[:, 0] - cam.cx) / cam.fx * z, (fl.uv[:, 1] - cam.cy) / cam.fy * z, z])
        T = se3_inverse(frames[k + 1].pose) @ f.pose
        y = x @ T[:3, :3].T + T[:3, 3]
        uv1 = np.column_stack([cam.fx * y[:, 0] / y[:, 2] + cam.cx, cam.fy * y[:, 1] / y[:, 2] + cam.cy])
        g = feats[k + 1]
        dist, j = cKDTree(g.uv).query(uv1, distance_upper_bound=3.0)
        jj = np.minimum(j, len(g) - 1)
        good &= np.isfinite(dist) & (g.octave[jj] == fl.octave) & (hamming(fl.desc, g.desc[jj]) < 40)
        for o in tm:
            m = good & (fl.octave == o)
            tm[o].append(np.column_stack([g.uv[jj[m]] - uv1[m], g.uv[jj[m]] - [cam.cx, cam.cy]]))
    for o in st:
        a = np.concatenate(st[o]) if st[o] else np.zeros(0)
        b = np.concatenate(tm[o]) if tm[o] else np.zeros((0, 4))
        b = b[np.all(np.abs(b[:, :2]) < 2.0, axis=1)]
        a = a[np.abs(a) < 2.0]
        if len(b) > 10:
            # Slope of the error against the distance from the principal point: a level-0 scale error.
            su = np.polyfit(b[:, 2], b[:, 0], 1)[0] * 1e6
            sv = np.polyfit(b[:, 3], b[:, 1], 1)[0] * 1e6
            tmp = f"{len(b):8d} {b[:, 0].mean():+8.3f} {b[:, 1].mean():+8.3f} {su:+13.0f} {sv:+13.0f}"
        else:
            tmp = f"{len(b):8d}"
        sm = f"{a.mean():+8.3f}" if len(a) else "       -"
        print(f"{o:6d} {len(a):8d} {sm} | {tmp}")


class StageRecorder:
    """Wraps the odometry module's pnp_ransac and refine_pose to keep each frame's PnP and refined poses T_w_c."""

    def __init__(self) -> None:
        self.pnp: list[np.ndarray | None] = []
        self.refined: list[np.ndarray | None] = []
        self._pnp = odometry_module.pnp_ransac
        self._refine = odometry_module.refine_pose

    def __enter__(self) -> "StageRecorder":
        def pnp(*a, **k):
            T, inl = self._pnp(*a, **k)
            self.pnp.append(None if T is None else T.copy())
            return T, inl

        def refine(*a, **k):
            est = self._refine(*a, **k)
            self.refined.append(est.pose.copy())
            return est

        odometry_module.pnp_ransac = pnp
        odometry_module.refine_pose = refine
        return self

    def __exit__(self, *exc) -> None:
        odometry_module.pnp_ransac = self._pnp
        odometry_module.refine_pose = self._refine


def step_ratio(est_a: np.ndarray, est_b: np.ndarray, true_a: np.ndarray, true_b: np.ndarray) -> tuple[float, float]:
    """|t_est| and |t_true| (m) of the relative motion a -> b."""
    te = (se3_inverse(est_a) @ est_b)[:3, 3]
    tt = (se3_inverse(true_a) @ true_b)[:3, 3]
    return float(np.linalg.norm(te)), float(np.linalg.norm(tt))


def scale_table(frames: list[Frame], cam: StereoCamera, params: FrontendParams, exact_positions: bool = False) -> dict:
    """Drive StereoOdometry over the frames; print the translation scale after PnP, refinement and BA."""
    true = np.array([se3_inverse(frames[0].pose) @ f.pose for f in frames])
    odo = StereoOdometry(cam, params)
    if exact_positions:
        exact_level0_positions(odo.extractor, (cam.height, cam.width))
    final = []
    with StageRecorder() as rec:
        for i, f in enumerate(frames):
            n_before = len(rec.pnp)
            res = odo.process(i, f.left, f.right)
            if len(rec.pnp) == n_before and i > 0:
                rec.pnp.append(None)
            if len(rec.refined) < len(rec.pnp):
                rec.refined.append(None)
            final.append(res.pose.copy())
    odo.close() if hasattr(odo, "close") else None
    kfs = [(kf.frame_index, kf.pose) for kf in odo.log.keyframes]
    rows = []
    for name, poses in (("PnP RANSAC", rec.pnp), ("motion-only refinement", rec.refined)):
        e, t = [], []
        for i in range(1, len(frames)):
            T = poses[i - 1]
            if T is None:
                continue
            a, b = step_ratio(final[i - 1], T, true[i - 1], true[i])
            e.append(a)
            t.append(b)
        rows.append((name, np.array(e), np.array(t)))
    e, t = [], []
    for (ia, Ta), (ib, Tb) in zip(kfs[:-1], kfs[1:]):
        a, b = step_ratio(Ta, Tb, true[ia], true[ib])
        e.append(a)
        t.append(b)
    rows.append(("windowed BA (keyframes)", np.array(e), np.array(t)))
    e, t = [], []
    for i in range(1, len(frames)):
        a, b = step_ratio(final[i - 1], final[i], true[i - 1], true[i])
        e.append(a)
        t.append(b)
    rows.append(("output trajectory", np.array(e), np.array(t)))
    print(f"\n3. translation scale |t_est| / |t_true| (true step {np.mean(rows[-1][2]):.3f} m/frame, "
          f"{len(kfs)} keyframes of {len(frames)} frames)")
    print(f"{'stage':26s} {'n':>4s} {'median step':>12s} {'mean step':>10s} {'whole run':>10s} {'(ppm off)':>10s}")
    out = {}
    for name, e, t in rows:
        m = t > 1e-3
        r = e[m] / t[m]
        whole = e[m].sum() / t[m].sum()
        out[name] = whole
        print(f"{name:26s} {m.sum():4d} {np.median(r):12.5f} {np.mean(r):10.5f} {whole:10.5f} "
              f"{(whole - 1) * 1e6:+10.0f}")
    # Drift of the end point relative to the distance travelled.
    end_err = np.linalg.norm(final[-1][:3, 3] - true[-1][:3, 3])
    print(f"end-point error {end_err:.3f} m over {np.sum(rows[-1][2]):.2f} m")
    print("\n4. disparity-offset estimator windows (delta px, sigma px, adopted):")
    for h in odo.offset.history:
        print(f"   delta {h.delta:+.4f}  sigma {h.sigma:.4f}  travel {h.translation:.1f} m  points {h.n_points}"
              f"  adopted {h.adopted} {h.reason}")
    if not odo.offset.history:
        print("   (no window solved)")
    out["offset"] = [h.delta for h in odo.offset.history]
    return out


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options (see --help)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", choices=("kitti", "sample"), default="kitti", help="rig and image size")
    p.add_argument("--frames", type=int, default=60, help="frames rendered and driven")
    p.add_argument("--start", type=int, default=0, help="first frame of the loop")
    p.add_argument("--loop-frames", type=int, default=130, help="frames for one loop (131 m): speed ~1 m/frame")
    p.add_argument("--stereo-every", type=int, default=3, help="every n-th frame for tables 1-2")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=0.0, help="Gaussian sensor noise, grey levels")
    p.add_argument("--blur", type=float, default=0.0, help="optical blur, Gaussian sigma in px")
    p.add_argument("--vignetting", type=float, default=0.0, help="brightness loss at the image corners (0..1)")
    p.add_argument("--supersample", type=int, default=1, help="rays per pixel per axis (anti-aliasing)")
    p.add_argument("--cache", default="", help="folder keeping rendered frames between runs (npz)")
    p.add_argument("--exact-octave-positions", action="store_true",
                   help="test the proposed features.py change: level-0 positions from the actual level sizes")
    p.add_argument("--no-odometry", action="store_true", help="tables 1-2 only")
    p.add_argument("--stereo-method", choices=("descriptor", "block"), default="descriptor",
                   help="frontend.stereo.method for table 1 and the odometry (table 2 matches descriptors)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Render, measure, print the tables; returns the exit status."""
    args = parse_args(argv)
    t0 = time.perf_counter()
    cam = rig(args.size)
    frames = render_frames(args, cam)
    print(f"rendered {len(frames)} frames {cam.width}x{cam.height} (noise {args.noise}, blur {args.blur}, "
          f"vignetting {args.vignetting}, supersample {args.supersample}) in {time.perf_counter() - t0:.1f} s")
    params = FrontendParams()
    params.stereo.method = args.stereo_method
    ex = OrbExtractor(params.features)
    if args.exact_octave_positions:
        exact_level0_positions(ex, (cam.height, cam.width))
    sub = frames[:: args.stereo_every]
    disparity_table(sub, cam, ex, params.stereo)
    keypoint_table(frames[:8], cam, ex, params.stereo)
    if not args.no_odometry:
        scale_table(frames, cam, params, args.exact_octave_positions)
    print(f"\ndone in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
