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
# How far from a file's end its format's closing marker is looked for (writers may pad a few bytes after it).
_TAIL_BYTES = 64
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class DamagedFrame(VslamError):
    """One frame's image is unreadable, truncated, of the wrong size or without its partner: the run skips the frame
    (or stops with this message under --strict). `path` is the file at fault, `reason` a short word for reports."""

    def __init__(self, message: str, path: Path | None, reason: str):
        super().__init__(message)
        self.path = path
        self.reason = reason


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


def pair_images(left: list[Path], right: list[Path], left_dir: Path,
                right_dir: Path) -> tuple[list[Path | None], list[Path | None]]:
    """Left and right image lists of equal length, one entry per frame. Folders naming both images of a frame alike
    (KITTI: 000020.png in each) are paired by name, a frame whose partner is missing getting None on that side (it
    is skipped when read); otherwise by sorted order, which needs equal counts (VslamError naming both folders)."""
    names_l = {p.stem: p for p in left}
    names_r = {p.stem: p for p in right}
    shared = names_l.keys() & names_r.keys()
    if len(shared) == len(left) == len(right):
        return list(left), list(right)
    if len(shared) >= 0.5 * max(len(left), len(right)):
        stems = sorted(names_l.keys() | names_r.keys())
        return [names_l.get(k) for k in stems], [names_r.get(k) for k in stems]
    check_pair_counts(left, right, left_dir, right_dir)
    return list(left), list(right)


def check_complete(path: Path) -> None:
    """DamagedFrame if a PNG or JPEG file ends before its closing marker (IEND / EOI): a copy cut off mid-file."""
    suffix = path.suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        return
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            size = f.seek(0, 2)
            f.seek(max(0, size - _TAIL_BYTES))
            tail = f.read()
    except OSError as exc:
        raise DamagedFrame(f"{path}: cannot read the image ({exc.strerror}); check the file's permissions", path,
                           "unreadable") from None
    if suffix == ".png":
        complete = not head.startswith(_PNG_SIGNATURE) or b"IEND" in tail
    else:
        complete = not head.startswith(b"\xff\xd8") or b"\xff\xd9" in tail
    if not complete:
        raise DamagedFrame(f"{path}: image is truncated ({size} bytes, no end marker); replace or delete this file",
                           path, "truncated")


def read_grey(path: Path | None, shape: tuple[int, int] | None = None, partner: Path | None = None) -> np.ndarray:
    """uint8 grey H x W image from `path` (colour converted, 16-bit scaled); DamagedFrame (a VslamError) if it is
    missing (None: the frame has only `partner`, its other image), truncated, unreadable, empty or not `shape`."""
    import cv2

    if path is None:
        raise DamagedFrame(f"{partner}: the other image of this stereo pair is missing; restore it or delete this one",
                           partner, "missing partner")
    if not path.is_file():
        raise DamagedFrame(f"{path}: image is missing; restore it or remove it from the sequence", path, "missing")
    check_complete(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise DamagedFrame(f"{path}: image is unreadable or empty; replace or delete this file", path, "unreadable")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise VslamError(f"{path}: unsupported pixel type {img.dtype}; convert the image to 8-bit")
    if shape is not None and img.shape != tuple(shape):
        raise DamagedFrame(
            f"{path}: image is {img.shape[1]}x{img.shape[0]} but the sequence is {shape[1]}x{shape[0]}; "
            "all frames of a sequence need the same size", path, "wrong size"
        )
    return img


def first_image(paths: list[Path | None], limit: int = 20) -> np.ndarray:
    """The first of the first `limit` images that reads (a damaged first frame is skipped like any other, so it must
    not decide the sequence's image size); VslamError naming the first file when none does."""
    first_error: DamagedFrame | None = None
    for p in paths[:limit]:
        if p is None:
            continue
        try:
            return read_grey(p)
        except DamagedFrame as exc:
            first_error = first_error or exc
    if first_error is not None:
        raise VslamError(f"{first_error} (and none of the first {limit} images reads)")
    raise VslamError(f"no image among the first {limit} frames; check the image folders")


def read_text(path: Path, what: str) -> str:
    """The text of `path` (UTF-8); VslamError naming the file when it cannot be read or is not text."""
    try:
        return Path(path).read_text()
    except UnicodeDecodeError:
        raise VslamError(f"{path}: not a text file ({what}); restore it") from None
    except OSError as exc:
        raise VslamError(f"{path}: cannot read it ({exc.strerror}); check the path and its permissions") from None


def read_yaml(path: Path, what: str) -> dict:
    """A YAML mapping from `path` (an OpenCV '%YAML:1.0' header line is dropped first); VslamError if not one."""
    import yaml

    path = require_file(path, what)
    text = "\n".join(line for line in read_text(path, what).splitlines() if not line.lstrip().startswith("%YAML"))
    data = parse_yaml(text, path, what)
    if not isinstance(data, dict):
        raise VslamError(f"{path}: expected a YAML mapping of keys to values ({what})")
    return data


def parse_yaml(text: str, path: Path | str, what: str) -> object:
    """yaml.safe_load of `text` read from `path`; VslamError naming the file for anything it cannot load (syntax,
    impossible dates, nesting too deep)."""
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        first = (str(exc).splitlines() or ["syntax error"])[0]
        raise VslamError(f"{path}: not valid YAML ({first}); fix the {what}") from None
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        # The safe loader's constructors raise these for values such as 2001-02-30 or very deep nesting.
        raise VslamError(f"{path}: not valid YAML ({type(exc).__name__}: {str(exc)[:60]}); fix the {what}") from None


def check_increasing(times: np.ndarray, path: Path, what: str = "timestamp") -> None:
    """VslamError naming the line of `path` where `times` (s) first fails to increase."""
    if len(times) > 1:
        bad = np.flatnonzero(~(np.diff(times) > 0))
        if len(bad):
            k = int(bad[0]) + 1
            raise VslamError(
                f"{path}: {what} {k + 1} ({times[k]:.9g} s) is not after {what} {k} ({times[k - 1]:.9g} s); "
                f"{what}s must increase: fix or regenerate the file"
            )


def read_times(path: Path, n_frames: int) -> np.ndarray:
    """Timestamps (N,) in seconds from a one-number-a-line file; VslamError if its length is not n_frames, a value is
    not a finite number, or they do not increase."""
    values = []
    for lineno, line in enumerate(read_text(path, "timestamps, one a line in seconds").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            values.append(float(s.split()[0].rstrip(",")))
        except ValueError:
            raise VslamError(f"{path}:{lineno}: not a timestamp in seconds: {s[:40]!r}") from None
        if not np.isfinite(values[-1]):
            raise VslamError(f"{path}:{lineno}: timestamp {s[:40]!r} is not a finite number of seconds; fix it")
    if len(values) != n_frames:
        raise VslamError(
            f"{path} has {len(values)} timestamps but there are {n_frames} frames; "
            "give one timestamp per frame (or delete the file to use nominal times)"
        )
    times = np.array(values, dtype=np.float64)
    check_increasing(times, path)
    return times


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
        """Read frame `index` as uint8 grey, rectified when the sequence has a rectifier; DamagedFrame when one of
        its images is missing, truncated, unreadable or of the wrong size."""
        left = read_grey(self._left[index], self._shape, partner=self._right[index])
        right = read_grey(self._right[index], self._shape, partner=self._left[index])
        if self._rectifier is not None:
            left = self._rectifier.remap(left, 0, str(self._left[index]))
            right = self._rectifier.remap(right, 1, str(self._right[index]))
        return StereoFrame(index, float(self._times[index]), left, right)
