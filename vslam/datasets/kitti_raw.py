"""KITTI raw layout: <date>/<date>_drive_NNNN_{sync|extract}/image_00|image_01/{data/*.png, timestamps.txt}.

The calibration is <date>/calib_cam_to_cam.txt. The rectified camera is P_rect_00 / P_rect_01 (S_rect_00
pixels). `_sync` images are already rectified; `_extract` images (raw, distorted, S_00 pixels) are rectified
here with K_0x, D_0x, R_rect_0x, P_rect_0x (maps built once, cv2.remap per frame). The layout is told from
the image size: S_rect_00 means rectified, S_00 means raw.
Timestamps: image_00/timestamps.txt (date-time strings) as seconds since the drive's first frame
(`time_origin` keeps the absolute numpy datetime64 of that frame). Ground truth only from a KITTI pose file
of cam0 poses given as `gt` (one per frame), or a TUM/EuRoC file on the same relative clock.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from vslam.datasets.base import (
    ImagePairSequence,
    check_increasing,
    first_image,
    list_images,
    pair_images,
    read_text,
    require_dir,
    require_file,
)
from vslam.datasets.ground_truth import ground_truth_for_frames
from vslam.datasets.kitti_odometry import projection, read_kitti_calib, stereo_camera_from_projections
from vslam.datasets.rectify import StereoRectification, StereoRectifier
from vslam.errors import VslamError

_DATE_TIME = re.compile(r"\d{4}-\d{2}-\d{2}[ T]\d{2}:\d{2}:\d{2}(\.\d{1,9})?")


def read_kitti_raw_timestamps(path: Path, n_frames: int) -> tuple[np.ndarray, np.datetime64]:
    """(seconds since the first line (N,), absolute datetime64 of the first line) of a KITTI raw timestamps.txt."""
    require_file(path, "KITTI raw timestamps")
    lines = [s.strip() for s in read_text(path, "KITTI raw timestamps").splitlines() if s.strip()]
    stamps = np.empty(len(lines), "datetime64[ns]")
    for lineno, line in enumerate(lines, 1):
        if not _DATE_TIME.fullmatch(line):
            raise VslamError(f"{path}: line {lineno} is not a KITTI date-time ({line[:40]!r}); expected "
                             "'YYYY-MM-DD hh:mm:ss.fffffffff'")
        try:
            stamps[lineno - 1] = np.datetime64(line.replace(" ", "T"), "ns")
        except (ValueError, TypeError, OverflowError) as exc:
            raise VslamError(f"{path}: line {lineno} is not a KITTI date-time ({str(exc)[:60]}); expected "
                             "'YYYY-MM-DD hh:mm:ss.fffffffff'") from None
        if np.isnat(stamps[lineno - 1]):
            raise VslamError(f"{path}: line {lineno} is not a KITTI date-time ({line[:40]!r}); expected "
                             "'YYYY-MM-DD hh:mm:ss.fffffffff'")
    if len(stamps) != n_frames:
        raise VslamError(
            f"{path} has {len(stamps)} timestamps but there are {n_frames} frames; "
            "give one timestamp per frame"
        )
    rel_ns = (stamps - stamps[0]).astype(np.int64)
    rel = rel_ns.astype(np.float64) * 1e-9
    check_increasing(rel, path)
    return rel, stamps[0]


def calib_vector(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    """Row `key` of calib_cam_to_cam.txt with exactly `size` numbers; VslamError naming the file otherwise."""
    v = calib.get(key)
    if v is None or v.size != size:
        found = "missing" if v is None else f"{v.size} numbers"
        raise VslamError(f"{path}: row '{key}:' is {found}, expected {size} numbers; use the date's calib_cam_to_cam.txt")
    return v


class KittiRaw(ImagePairSequence):
    """A KITTI raw drive folder (`_sync` rectified or `_extract` raw); calib_cam_to_cam.txt in its parent."""

    format = "kitti_raw"

    def __init__(self, path: str | Path, gt: str | Path | None = None) -> None:
        self.path = require_dir(Path(path), "KITTI raw drive folder")
        left_dir = require_dir(self.path / "image_00" / "data", "left images of a KITTI raw drive")
        right_dir = require_dir(self.path / "image_01" / "data", "right images of a KITTI raw drive")
        self._left, self._right = pair_images(list_images(left_dir), list_images(right_dir), left_dir, right_dir)

        calib_path = self.path.parent / "calib_cam_to_cam.txt"
        if not calib_path.is_file() and (self.path / "calib_cam_to_cam.txt").is_file():
            calib_path = self.path / "calib_cam_to_cam.txt"
        if not calib_path.is_file():
            raise VslamError(
                f"{calib_path}: file not found; KITTI raw needs the date's calib_cam_to_cam.txt next to the drive folder"
            )
        calib = read_kitti_calib(calib_path)
        P_left = projection(calib, "P_rect_00", calib_path)
        P_right = projection(calib, "P_rect_01", calib_path)
        s_rect = calib_vector(calib, "S_rect_00", 2, calib_path)
        if not (np.all(np.isfinite(s_rect)) and np.all(s_rect >= 1)):
            raise VslamError(f"{calib_path}: row 'S_rect_00:' must be the image width and height in pixels; found "
                             f"{s_rect.tolist()}")
        w_rect, h_rect = (int(x) for x in s_rect)

        first = first_image(self._left)
        h, w = first.shape
        s00 = calib.get("S_00")
        raw_size = (int(s00[0]), int(s00[1])) if s00 is not None and s00.size == 2 and np.all(np.isfinite(s00)) \
            else None
        self._rectifier: StereoRectifier | None = None
        if (w, h) == (w_rect, h_rect) and not self.path.name.endswith("_extract"):
            self._shape = (h, w)
        elif raw_size is not None and (w, h) == raw_size:
            K = [calib_vector(calib, f"K_0{i}", 9, calib_path).reshape(3, 3) for i in (0, 1)]
            D = [calib_vector(calib, f"D_0{i}", 5, calib_path) for i in (0, 1)]
            R = [calib_vector(calib, f"R_rect_0{i}", 9, calib_path).reshape(3, 3) for i in (0, 1)]
            rect = StereoRectification(R[0], R[1], P_left, P_right)
            self._rectifier = StereoRectifier(K[0], D[0], K[1], D[1], rect, (w, h), (w_rect, h_rect), str(calib_path))
            self._shape = (h, w)
        else:
            raise VslamError(
                f"{self._left[0]}: image is {w}x{h}, but {calib_path} gives S_rect_00 {w_rect}x{h_rect} (rectified) "
                f"and S_00 {raw_size} (raw); use the calibration of this drive's date"
            )
        self.rectified_on_load = self._rectifier is not None
        self.camera = stereo_camera_from_projections(P_left, P_right, w_rect, h_rect, calib_path)

        self._times, self.time_origin = read_kitti_raw_timestamps(self.path / "image_00" / "timestamps.txt", len(self._left))
        if gt is not None:
            self.ground_truth, self.ground_truth_frames, _ = ground_truth_for_frames(gt, self._times)
