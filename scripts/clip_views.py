"""KITTI-odometry-layout views of any stereo clip, made on the fly for benchmarks (no copies in the repository).

A view is a folder `OUT/sequences/00/{image_0,image_1,calib.txt,times.txt}` and `OUT/poses/00.txt`, holding a
chosen list of the clip's frames (any order, repeats allowed: every 2nd frame, reversed playback, forward-backward
laps). Frames are symlinks to the clip's own files when the clip is rectified on disk and no image transform is
asked for; otherwise the rectified (and transformed) frames are written as PNG. Ground truth, when the clip has it
for every chosen frame, is re-expressed relative to the view's first frame (T_0^-1 T_k), as KITTI stores it.
Timestamps are the cumulative |dt| along the chosen frames, so they increase for reversed playback and laps too.

Both `vslam run` and the peers (`../shared/peers/run.sh`, which read only this layout) run on a view.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable, Sequence as SeqLike
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
DATA = SHARED / "data"
RAW_0001 = DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"
RAW_0001_GT = DATA / "kitti_raw" / "ground_truth" / "2011_09_26_drive_0001_sync.txt"
S2 = DATA / "kitti_odometry" / "sequences" / "S2"
SAMPLE = ROOT / "sequences" / "sample"

ImageTransform = Callable[[np.ndarray, int, str], np.ndarray]  # (grey image, frame position, "left"|"right")


def open_clip(path: str | Path, gt: str | Path | None = None):
    """The vslam Sequence of a clip folder (format detected), with ground truth from `gt` when given."""
    from vslam.datasets import open_sequence

    return open_sequence(str(path), gt=None if gt is None else str(gt))


def _view_times(times: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Increasing timestamps (s) of the view: cumulative |dt| along `frames` (a repeated frame adds the median dt)."""
    t = times[frames]
    dt = np.abs(np.diff(t))
    step = float(np.median(np.abs(np.diff(times)))) if len(times) > 1 else 0.1
    dt[dt == 0] = step
    return np.concatenate([[0.0], np.cumsum(dt)])


def _ground_truth_poses(seq, frames: np.ndarray) -> np.ndarray | None:
    """Ground-truth T_w_c (M, 4, 4) of `frames` relative to the first of them, or None when some frame has none."""
    gt = getattr(seq, "ground_truth", None)
    if gt is None:
        return None
    gt_frames = getattr(seq, "ground_truth_frames", None)
    gt_frames = np.arange(len(gt)) if gt_frames is None else np.asarray(gt_frames)
    where = np.full(len(seq), -1, np.int64)
    where[gt_frames] = np.arange(len(gt_frames))
    k = where[frames]
    if np.any(k < 0):
        return None
    poses = gt.poses[k]
    return np.linalg.inv(poses[0]) @ poses


def _link_or_write(src: Path | None, image: Callable[[], np.ndarray], dst: Path) -> None:
    """Symlink dst -> src when src is given, else write image() as PNG."""
    if src is not None:
        os.symlink(os.path.abspath(src), dst)
        return
    import cv2

    if not cv2.imwrite(str(dst), image()):
        raise OSError(f"could not write {dst}")


def write_view(
    seq, out: str | Path, frames: SeqLike[int] | np.ndarray | None = None, transform: ImageTransform | None = None,
) -> Path:
    """Write a KITTI-odometry view of Sequence `seq` holding `frames` (default all) at `out`; returns the sequence
    folder out/sequences/00 (what `vslam run` and the peers take). `transform(img, k, side)` alters frame k's image."""
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    frames = np.arange(len(seq)) if frames is None else np.asarray(frames, dtype=np.int64)
    sdir = out / "sequences" / "00"
    (sdir / "image_0").mkdir(parents=True)
    (sdir / "image_1").mkdir()
    cam = seq.camera
    P0 = np.array([[cam.fx, 0, cam.cx, 0], [0, cam.fy, cam.cy, 0], [0, 0, 1, 0]], dtype=np.float64)
    P1 = P0.copy()
    P1[0, 3] = -cam.fx * cam.baseline
    rows = [f"{k}: " + " ".join(f"{v:.12e}" for v in P.ravel()) for k, P in (("P0", P0), ("P1", P1))]
    (sdir / "calib.txt").write_text("\n".join(rows) + "\n")
    times = _view_times(seq.timestamps(), frames)
    (sdir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    # Symlinks only where the files on disk are the rectified grey frames vslam reads.
    on_disk = (transform is None and getattr(seq, "_rectifier", None) is None and hasattr(seq, "_left"))
    cache: dict[int, object] = {}

    def frame(i: int):
        if i not in cache:
            cache.clear()
            cache[i] = seq[int(i)]
        return cache[i]

    for k, i in enumerate(frames):
        for side, sub, files in (("left", "image_0", "_left"), ("right", "image_1", "_right")):
            src = None
            if on_disk:
                src = getattr(seq, files)[int(i)]
                if Path(src).suffix.lower() != ".png":
                    src = None

            def image(side=side, i=i, k=k):
                img = getattr(frame(i), side)
                return img if transform is None else transform(img, k, side)

            _link_or_write(src, image, sdir / sub / f"{k:06d}.png")
    gt = _ground_truth_poses(seq, frames)
    if gt is not None:
        (out / "poses").mkdir()
        with open(out / "poses" / "00.txt", "w") as f:
            for T in gt:
                f.write(" ".join(f"{v:.12e}" for v in T[:3, :].ravel()) + "\n")
    return sdir


def write_view_cached(
    seq, out: str | Path, frames: SeqLike[int] | np.ndarray | None = None, transform: ImageTransform | None = None,
    key: dict | None = None,
) -> Path:
    """write_view, skipped when out/view.json records the same source, frames and `key` (a JSON-able description
    of `transform`, which cannot be compared itself); returns the sequence folder out/sequences/00."""
    import json

    out = Path(out)
    frames = np.arange(len(seq)) if frames is None else np.asarray(frames, dtype=np.int64)
    manifest = {
        "source": str(getattr(seq, "path", "")) or repr(type(seq).__name__),
        "n_source_frames": len(seq),
        "ground_truth": getattr(seq, "ground_truth", None) is not None,
        "frames": [int(i) for i in frames],
        "transform": None if transform is None else (key if key is not None else "uncached"),
    }
    sdir = out / "sequences" / "00"
    stamp = out / "view.json"
    if manifest["transform"] != "uncached" and stamp.is_file() and (sdir / "times.txt").is_file():
        try:
            if json.loads(stamp.read_text()) == manifest:
                return sdir
        except ValueError:
            pass
    sdir = write_view(seq, out, frames, transform)
    stamp.write_text(json.dumps(manifest) + "\n")  # written last: a half-written view is never reused
    return sdir


def forward_backward_laps(n: int, laps: int) -> np.ndarray:
    """Frame indices of `laps` passes over a clip of n frames, alternately forward and backward, without repeating
    the turning frame: 0..n-1, n-2..0, 1..n-1, ..."""
    out = [np.arange(n)]
    for lap in range(1, laps):
        seg = np.arange(n - 2, -1, -1) if lap % 2 else np.arange(1, n)
        out.append(seg)
    return np.concatenate(out)


def brightness_noise(gain: float, noise_sigma: float, seed: int = 0) -> ImageTransform:
    """An image transform: grey values x gain, plus Gaussian noise of noise_sigma grey levels (seeded per frame)."""

    def apply(img: np.ndarray, k: int, side: str) -> np.ndarray:
        rng = np.random.default_rng([seed, k, 0 if side == "left" else 1])
        out = img.astype(np.float32) * gain + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    return apply


def shared_data_missing() -> str | None:
    """A reason string when ../shared/data is absent (benchmarks then skip its clips), else None."""
    if not DATA.is_dir():
        return f"{DATA} not found: the shared reference data must sit beside the project"
    return None


if __name__ == "__main__":  # a quick manual check: python scripts/clip_views.py CLIP OUT [every]
    clip = open_clip(sys.argv[1])
    step = int(sys.argv[3]) if len(sys.argv) > 3 else 1
    print(write_view(clip, sys.argv[2], np.arange(0, len(clip), step)))
