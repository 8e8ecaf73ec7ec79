#!/usr/bin/env python3
"""Generate the built-in synthetic stereo sample in the KITTI odometry layout (deterministic for a seed).

    python scripts/make_sample.py -o sequences/sample [--frames 200] [--width 640 --height 200] [--seed 0]

writes  OUT/sequences/00/{image_0,image_1}/NNNNNN.png, OUT/sequences/00/{calib.txt,times.txt},
        OUT/poses/00.txt (cam0 T_w_c, first pose identity) and OUT/generation.json (the parameters used).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vslam.geometry.camera import StereoCamera
from vslam.simulation import build_city_block, drive_loop, relative_to_first, render_stereo
from vslam.simulation.trajectory import loop_path, path_length
from vslam.trajectory import Trajectory, write_kitti

BASELINE_M = 0.54
RATE_HZ = 10.0


def sample_camera(width: int, height: int) -> StereoCamera:
    """KITTI-like rectified rig scaled to the image size: fx = fy = 0.6 * width, centred principal point."""
    f = round(0.6 * width, 1)
    return StereoCamera(f, f, (width - 1) / 2, (height - 1) / 2, BASELINE_M, width, height)


def write_calib(path: Path, cam: StereoCamera) -> None:
    """KITTI calib.txt with P0 (left) and P1 (right, P1[0,3] = -fx * baseline), 12 numbers a row."""
    K = cam.K
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -cam.fx * cam.baseline
    with open(path, "w") as f:
        for name, P in (("P0", P0), ("P1", P1)):
            f.write(name + ": " + " ".join(f"{x:.12e}" for x in P.reshape(-1)) + "\n")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options (see --help)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-o", "--output", required=True, type=Path, help="root of the KITTI odometry layout to write")
    p.add_argument("--frames", type=int, default=200, help="number of stereo frames (one loop + overlap)")
    p.add_argument("--width", type=int, default=640, help="image width in pixels")
    p.add_argument("--height", type=int, default=200, help="image height in pixels")
    p.add_argument("--seed", type=int, default=0, help="seed of the world's textures and of the image noise")
    p.add_argument("--noise", type=float, default=0.0,
                   help="Gaussian image noise, grey levels (std); 0 keeps the PNGs small enough to commit")
    p.add_argument("--overlap", type=float, default=12.0, help="metres driven past the start to close the loop")
    p.add_argument("--supersample", type=int, default=1, help="rays per pixel along each axis (anti-aliasing)")
    p.add_argument("--sequence", default="00", help="sequence name under OUT/sequences/")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Render the sample and write it in the KITTI odometry layout; returns the exit status."""
    args = parse_args(argv)
    if args.frames < 2 or args.width < 16 or args.height < 16:
        print("error: need --frames >= 2 and images of at least 16x16 pixels", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    cam = sample_camera(args.width, args.height)
    scene = build_city_block(args.seed)
    times, poses_s = drive_loop(scene.layout, args.frames, RATE_HZ, args.overlap)
    seq = args.output / "sequences" / args.sequence
    dirs = [seq / "image_0", seq / "image_1"]
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.png"):  # a shorter re-run must not leave stale frames behind
            old.unlink()
    (args.output / "poses").mkdir(parents=True, exist_ok=True)
    png = [cv2.IMWRITE_PNG_COMPRESSION, 9]
    for i in tqdm(range(args.frames), desc="rendering", unit="frame", file=sys.stderr):
        rng = np.random.default_rng([args.seed, i])  # per-frame stream: any frame can be re-rendered alone
        left, right, _ = render_stereo(scene, cam, poses_s[i], args.noise, rng, args.supersample)
        cv2.imwrite(str(dirs[0] / f"{i:06d}.png"), left, png)
        cv2.imwrite(str(dirs[1] / f"{i:06d}.png"), right, png)
    write_calib(seq / "calib.txt", cam)
    np.savetxt(seq / "times.txt", times, fmt="%.6e")
    gt = Trajectory(times, relative_to_first(poses_s))
    write_kitti(args.output / "poses" / f"{args.sequence}.txt", gt)
    steps = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)
    meta = {
        "generator": "scripts/make_sample.py (vslam.simulation)",
        "seed": args.seed, "frames": args.frames, "width": args.width, "height": args.height,
        "noise_sigma": args.noise, "supersample": args.supersample, "rate_hz": RATE_HZ,
        "camera": cam.to_dict(),
        "loop_length_m": round(path_length(loop_path(scene.layout)), 3),
        "path_length_m": round(float(steps.sum()), 3), "overlap_m": args.overlap,
        "planes": len(scene.planes),
    }
    (args.output / "generation.json").write_text(json.dumps(meta, indent=2) + "\n")
    size = sum(p.stat().st_size for d in dirs for p in d.glob("*.png"))
    print(f"wrote {args.frames} stereo pairs {args.width}x{args.height} to {seq}/image_0,image_1 "
          f"({size / 1e6:.1f} MB of PNG)")
    print(f"wrote {seq / 'calib.txt'} (fx {cam.fx}, baseline {cam.baseline} m), {seq / 'times.txt'} ({RATE_HZ:g} Hz)")
    print(f"wrote {args.output / 'poses' / (args.sequence + '.txt')} (ground truth, {steps.sum():.1f} m driven, "
          f"loop {meta['loop_length_m']:.1f} m) and {args.output / 'generation.json'}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
