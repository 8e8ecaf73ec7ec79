"""Calibration image pairs on disk: glob expansion, pairing by sorted order, grey loading and size checks."""

from __future__ import annotations

import glob
from pathlib import Path

import cv2
import numpy as np

from vslam.errors import VslamError


def expand_glob(pattern: str, side: str) -> list[Path]:
    """Files matching a shell glob (a folder means all images in it), sorted by name; VslamError when none."""
    p = Path(pattern).expanduser()
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in {".png", ".jpg", ".jpeg", ".bmp", ".tif",
                                                                      ".tiff", ".pgm", ".ppm"})
    else:
        files = sorted(Path(f) for f in glob.glob(str(p)) if Path(f).is_file())
    if not files:
        raise VslamError(
            f"--{side} {pattern!r}: no images match; quote the pattern so the shell does not expand it, e.g. "
            f"--{side} 'calib/{side}*.png'"
        )
    return files


def pair_images(left_pattern: str, right_pattern: str) -> list[tuple[Path, Path]]:
    """(left, right) image paths paired by sorted order of the two globs; VslamError if the counts differ."""
    left = expand_glob(left_pattern, "left")
    right = expand_glob(right_pattern, "right")
    if len(left) != len(right):
        raise VslamError(
            f"--left {left_pattern!r} matches {len(left)} images but --right {right_pattern!r} matches "
            f"{len(right)}; pairs are made by sorted order, so both globs must match the same number of images "
            f"(first left {left[0].name}, first right {right[0].name})"
        )
    overlap = set(left) & set(right)
    if overlap:
        raise VslamError(f"--left and --right both match {sorted(overlap)[0]}; give one glob per camera")
    return list(zip(left, right))


def read_grey(path: Path) -> np.ndarray:
    """uint8 grey H x W image from a file (colour converted, 16-bit scaled); VslamError if unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise VslamError(f"{path}: cannot read this image (not an image file, or corrupt); remove it or fix it")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img, dtype=np.uint8)


def check_size(img: np.ndarray, path: Path, expected: tuple[int, int] | None, first: Path | None) -> tuple[int, int]:
    """(width, height) of `img`, or a VslamError naming both files when it differs from `expected`."""
    size = (int(img.shape[1]), int(img.shape[0]))
    if expected is not None and size != expected:
        raise VslamError(
            f"{path} is {size[0]}x{size[1]} but {first} is {expected[0]}x{expected[1]}; all calibration images "
            f"of both cameras must have the same size (the size the rig records at)"
        )
    return size
