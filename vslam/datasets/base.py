"""The interface every dataset format implements, and the file checks all formats share."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.camera import StereoCamera
from vslam.trajectory.core import Trajectory

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")


@dataclass
class StereoFrame:
    """One rectified stereo pair: frame index, timestamp in seconds, uint8 grey left and right H x W images."""

    index: int
    timestamp: float
    left: np.ndarray
    right: np.ndarray


class Sequence(ABC):
    """A stereo sequence on disk: len(), indexing and iteration give rectified StereoFrames."""

    format: str = "unknown"
    camera: StereoCamera
    ground_truth: Trajectory | None = None
    # Frame indices (M,) of the ground-truth poses: ground_truth.poses[k] is the left camera at frame [k].
    ground_truth_frames: np.ndarray | None = None
    path: Path | None = None

    @abstractmethod
    def __len__(self) -> int:
        """Number of stereo frames."""

    @abstractmethod
    def timestamps(self) -> np.ndarray:
        """Timestamps (N,) of all frames in seconds."""

    @abstractmethod
    def load(self, index: int) -> StereoFrame:
        """Read, convert and rectify frame `index` (0-based)."""

    def __getitem__(self, index: int) -> StereoFrame:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range for a sequence of {n} frames")
        return self.load(index)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.load(i)


def require_dir(path: Path, what: str) -> Path:
    """`path` if it is a folder, else a VslamError saying what was expected there."""
    path = Path(path)
    if not path.is_dir():
        raise VslamError(f"{path}: folder not found ({what}); check the path")
    return path


def require_file(path: Path, what: str) -> Path:
    """`path` if it is a file, else a VslamError saying what was expected there."""
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: file not found ({what}); check the path")
    return path


def list_images(folder: Path) -> list[Path]:
    """Image files in `folder`, sorted by name; VslamError if there are none."""
    folder = require_dir(folder, "image folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise VslamError(f"{folder}: no images (.png/.jpg) in this folder; put the frames there")
    return files


def check_pair_counts(left: list[Path], right: list[Path], left_dir: Path, right_dir: Path) -> None:
    """VslamError if the left and right folders hold different numbers of images."""
    if len(left) != len(right):
        raise VslamError(
            f"{left_dir} has {len(left)} images but {right_dir} has {len(right)}; "
            "left and right need one image each per frame (remove the unpaired ones)"
        )


def read_grey(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """uint8 grey H x W image from `path` (colour converted, 16-bit scaled); VslamError if unreadable/empty."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise VslamError(f"{path}: image is unreadable or empty; replace or delete this file")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise VslamError(f"{path}: unsupported pixel type {img.dtype}; convert the image to 8-bit")
    if shape is not None and img.shape != tuple(shape):
        raise VslamError(
            f"{path}: image is {img.shape[1]}x{img.shape[0]} but the sequence is {shape[1]}x{shape[0]}; "
            "all frames of a sequence need the same size"
        )
    return img


def read_yaml(path: Path, what: str) -> dict:
    """A YAML mapping from `path` (an OpenCV '%YAML:1.0' header line is dropped first); VslamError if not one."""
    import yaml

    path = require_file(path, what)
    text = "\n".join(line for line in path.read_text().splitlines() if not line.lstrip().startswith("%YAML"))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise VslamError(f"{path}: not valid YAML ({str(exc).splitlines()[0]}); fix the {what}") from None
    if not isinstance(data, dict):
        raise VslamError(f"{path}: expected a YAML mapping of keys to values ({what})")
    return data


def read_times(path: Path, n_frames: int) -> np.ndarray:
    """Timestamps (N,) in seconds from a one-number-a-line file; VslamError if its length is not n_frames."""
    values = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            try:
                values.append(float(s.split()[0].rstrip(",")))
            except ValueError:
                raise VslamError(f"{path}:{lineno}: not a timestamp in seconds: {s[:40]!r}") from None
    if len(values) != n_frames:
        raise VslamError(
            f"{path} has {len(values)} timestamps but there are {n_frames} frames; "
            "give one timestamp per frame (or delete the file to use nominal times)"
        )
    return np.array(values, dtype=np.float64)


class ImagePairSequence(Sequence):
    """A Sequence read from sorted left/right image files with timestamps, rectified on load when it has a rectifier.

    Subclasses set `_left`, `_right` (equal-length lists of paths), `_times` (N,) seconds, `_shape` (H, W) of the
    images on disk, and `_rectifier` (an object with remap(image, side, name), or None for rectified input).
    """

    _left: list[Path]
    _right: list[Path]
    _times: np.ndarray
    _shape: tuple[int, int] | None = None
    _rectifier = None

    def __len__(self) -> int:
        return len(self._left)

    def timestamps(self) -> np.ndarray:
        """Frame timestamps (N,) in seconds, on the clock the format's module docstring names."""
        return self._times.copy()

    def load(self, index: int) -> StereoFrame:
        """Read frame `index` as uint8 grey, rectified when the sequence has a rectifier."""
        left = read_grey(self._left[index], self._shape)
        right = read_grey(self._right[index], self._shape)
        if self._rectifier is not None:
            left = self._rectifier.remap(left, 0, str(self._left[index]))
            right = self._rectifier.remap(right, 1, str(self._right[index]))
        return StereoFrame(index, float(self._times[index]), left, right)
