"""Calibration image pairs on disk: glob expansion, pairing by sorted order, grey loading and size checks."""

from __future__ import annotations

import glob
from pathlib import Path

import cv2
import numpy as np

from vslam.errors import VslamError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


def expand_glob(patterns: str | list[str], side: str) -> list[Path]:
    """Files matching shell globs, file names or folders (all images in it), sorted by name; VslamError when none.

    A list is accepted so that an unquoted glob the shell already expanded works as well as a quoted one.
    """
    patterns = [patterns] if isinstance(patterns, (str, Path)) else list(patterns)
    files: set[Path] = set()
    for pattern in patterns:
        p = Path(pattern).expanduser()
        if p.is_dir():
            files.update(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        else:
            files.update(Path(f) for f in glob.glob(str(p)) if Path(f).is_file())
    if not files:
        shown = " ".join(map(str, patterns))
        raise VslamError(
            f"--{side} {shown!r}: no images match; check the path, e.g. --{side} 'calib/{side}*.png' or a folder"
        )
    return sorted(files)


def pair_images(left_pattern: str | list[str], right_pattern: str | list[str]) -> list[tuple[Path, Path]]:
    """(left, right) image paths paired by sorted order of the two globs; VslamError if the counts differ."""
    left = expand_glob(left_pattern, "left")
    right = expand_glob(right_pattern, "right")
    if len(left) != len(right):
        raise VslamError(
            f"--left matches {len(left)} images ({left[0].parent}/{left[0].name} ...) but --right matches "
            f"{len(right)} ({right[0].parent}/{right[0].name} ...); pairs are made by sorted order, so both must "
            f"match the same number of images: remove the images without a partner"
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


def display_names(pairs: list[tuple[Path, Path]]) -> tuple[list[str], list[str]]:
    """Short names of the left and right images for messages: file names, or folder/file when names repeat."""
    left = [p[0].name for p in pairs]
    right = [p[1].name for p in pairs]
    if len(set(left) | set(right)) < 2 * len(pairs):
        left = [f"{p[0].parent.name}/{p[0].name}" for p in pairs]
        right = [f"{p[1].parent.name}/{p[1].name}" for p in pairs]
    return left, right
