"""calib.yaml, vslam's stereo calibration file: the `StereoCalibration` type, its reader and its writer.

`vslam calibrate` writes it, the folder loader (`vslam.datasets.folder`) reads it. Format (calib/README.md):
    image_size: [width, height]                                  # pixels
    left:  {K: [[fx,0,cx],[0,fy,cy],[0,0,1]], D: [k1,k2,p1,p2,k3]}   # OpenCV distortion order
    right: {K: ..., D: ...}
    R: 3x3, T: [tx, ty, tz]        # x_right = R @ x_left + T, metres (cv2.stereoCalibrate convention)
    rectification: {R1, R2, P1, P2, Q}   # optional (Q too), as cv2.stereoRectify returns them
    rms_px: float                  # optional; any other key is kept in `extra` and written back
Without `rectification` it is computed with `stereo_rectify` (cv2.stereoRectify, alpha=0, CALIB_ZERO_DISPARITY).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.datasets.base import read_yaml
from vslam.datasets.rectify import StereoRectification, stereo_rectify
from vslam.errors import VslamError

_HEADER = """\
# Stereo calibration written by vslam.
# Pixels, metres. K: 3x3 intrinsics; D: [k1, k2, p1, p2, k3] (OpenCV plumb-bob model).
# Extrinsics as cv2.stereoCalibrate: x_right = R @ x_left + T (points in the left / right camera frames).
# rectification: cv2.stereoRectify(alpha=0, CALIB_ZERO_DISPARITY) of image_size: R1/R2 rotate the left/right
# camera into the rectified frames, P1/P2 project from them; P2[0][3] = -fx * baseline.
"""

_KNOWN_KEYS = ("image_size", "left", "right", "R", "T", "rectification", "rms_px")
_RECT_SHAPES = {"R1": (3, 3), "R2": (3, 3), "P1": (3, 4), "P2": (3, 4)}
# OpenCV's distortion models: plumb-bob (4, 5), rational (8), thin prism (12), tilted (14).
_DISTORTION_SIZES = (4, 5, 8, 12, 14)


@dataclass
class StereoCalibration:
    """Intrinsics, distortion, extrinsics (x_right = R x_left + T, metres) and rectification of a stereo rig."""

    image_size: tuple[int, int]  # (width, height) in pixels
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray | None  # None when a file's rectification block gives no Q
    rms_px: float  # stereo RMS reprojection error in px, NaN when unknown
    extra: dict = field(default_factory=dict)  # other calib.yaml keys (board, date, source, ...), written back

    @classmethod
    def from_extrinsics(
        cls, image_size: tuple[int, int], K1: np.ndarray, D1: np.ndarray, K2: np.ndarray, D2: np.ndarray,
        R: np.ndarray, T: np.ndarray, rms_px: float = float("nan"), extra: dict | None = None,
    ) -> StereoCalibration:
        """Calibration whose rectification is computed by `stereo_rectify` at `image_size` (width, height) px."""
        size = (int(image_size[0]), int(image_size[1]))
        T = np.ravel(np.asarray(T, np.float64))
        rect = stereo_rectify(K1, D1, K2, D2, R, T, size)
        return cls(size, K1, D1, K2, D2, R, T, rect.R1, rect.R2, rect.P1, rect.P2, rect.Q, float(rms_px),
                   dict(extra or {}))

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres in metres."""
        return float(np.linalg.norm(self.T))

    @property
    def rectified_baseline_m(self) -> float:
        """Signed rectified baseline -P2[0,3]/P2[0,0] in metres (positive when the right camera is on the right)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def rectification(self) -> StereoRectification:
        """The rectification R1, R2, P1, P2 (and Q) as one value, for building remap tables."""
        return StereoRectification(self.R1, self.R2, self.P1, self.P2, self.Q)

    def is_rectified(self) -> bool:
        """True when the images need no remap: zero distortion, R = I, T along x, equal intrinsics."""
        return (
            not np.any(self.D1) and not np.any(self.D2)
            and np.allclose(self.R, np.eye(3), atol=1e-12, rtol=0)
            and self.T[1] == 0 and self.T[2] == 0
            and np.allclose(self.K1, self.K2, atol=1e-12, rtol=0)
        )


def _matrix(value: object, shape: tuple[int, ...], key: str, path: Path) -> np.ndarray:
    """`value` as a float64 array of `shape` with finite entries; VslamError naming the file and the key otherwise."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        a = None
    if a is None or a.size != int(np.prod(shape)) or not np.all(np.isfinite(a)):
        raise VslamError(
            f"{path}: '{key}' must be {' x '.join(map(str, shape))} finite numbers; found {value!r} "
            "(see calib/README.md for the calib.yaml format)"
        )
    return a.reshape(shape)


def _distortion(value: object, key: str, path: Path) -> np.ndarray:
    """Distortion coefficients (4, 5, 8, 12 or 14 finite numbers, OpenCV order); none given means no distortion."""
    if value is None:
        return np.zeros(5)
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        a = None
    if a is None or a.size not in _DISTORTION_SIZES or not np.all(np.isfinite(a)):
        found = f"{a.size} coefficients" if a is not None else f"{value!r}"
        raise VslamError(f"{path}: '{key}' has {found}; give finite [k1, k2, p1, p2, k3] (OpenCV order)")
    return a


def _camera(doc: dict, side: str, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """K (3x3, px) and D of the `side` ('left' / 'right') entry of a calib.yaml."""
    c = doc[side]
    if not isinstance(c, dict) or "K" not in c:
        raise VslamError(f"{path}: '{side}' must be a mapping with K (3x3) and D (distortion)")
    K = _matrix(c["K"], (3, 3), f"{side}.K", path)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
        raise VslamError(f"{path}: '{side}.K' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with positive focal "
                         f"lengths; found {K.tolist()}")
    return K, _distortion(c.get("D"), f"{side}.D", path)


def _rectification(value: object, path: Path) -> dict[str, np.ndarray | None]:
    """R1, R2, P1, P2 and (optional, else None) Q of a calib.yaml's `rectification` entry."""
    if not isinstance(value, dict) or not all(k in value for k in _RECT_SHAPES):
        raise VslamError(
            f"{path}: 'rectification' needs R1, R2 (3x3) and P1, P2 (3x4) as cv2.stereoRectify gives; "
            "or delete the entry to let vslam compute it"
        )
    rect = {k: _matrix(value.get(k), s, f"rectification.{k}", path) for k, s in _RECT_SHAPES.items()}
    rect["Q"] = _matrix(value["Q"], (4, 4), "rectification.Q", path) if value.get("Q") is not None else None
    return rect


def read_calib_yaml(path: str | Path) -> StereoCalibration:
    """Read and check a calib.yaml; without a `rectification` entry it is computed with `stereo_rectify`."""
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: calibration file not found; run `vslam calibrate ... -o DIR` to make one")
    doc = read_yaml(path, "stereo calibration calib.yaml")
    for key in ("image_size", "left", "right", "R", "T"):
        if key not in doc:
            raise VslamError(
                f"{path}: no '{key}' entry; calib.yaml needs image_size, left {{K, D}}, right {{K, D}}, R, T "
                "(write it with `vslam calibrate`)"
            )
    w, h = _matrix(doc["image_size"], (2,), "image_size", path)
    if not (0 < w <= 100_000 and 0 < h <= 100_000 and w == int(w) and h == int(h)):
        raise VslamError(f"{path}: 'image_size' must be [width, height] in whole pixels; found {doc['image_size']!r}")
    image_size = (int(w), int(h))
    (K1, D1), (K2, D2) = _camera(doc, "left", path), _camera(doc, "right", path)
    R = _matrix(doc["R"], (3, 3), "R", path)
    T = _matrix(doc["T"], (3,), "T", path)
    if not np.linalg.norm(T) > 0:
        raise VslamError(f"{path}: 'T' is zero: the two cameras need a baseline (x_right = R x_left + T, metres)")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > 1e-3:
        raise VslamError(
            f"{path}: 'R' is not a rotation matrix (det {det:.4f}, must be 1); give the left-to-right rotation "
            "of cv2.stereoCalibrate, row by row"
        )
    rms = doc.get("rms_px")
    try:
        rms_px = float(rms) if rms is not None else float("nan")
    except (TypeError, ValueError):
        raise VslamError(f"{path}: 'rms_px' must be a number of pixels; found {rms!r}") from None
    extra = {k: v for k, v in doc.items() if k not in _KNOWN_KEYS}
    if doc.get("rectification") is None:
        import cv2

        try:
            calib = StereoCalibration.from_extrinsics(image_size, K1, D1, K2, D2, R, T, rms_px, extra)
        except cv2.error as exc:
            raise VslamError(f"{path}: OpenCV cannot rectify this calibration ({str(exc).strip().splitlines()[-1][:80]});"
                             " check K, D, R and T, or recalibrate") from None
        if not all(np.all(np.isfinite(m)) for m in (calib.R1, calib.R2, calib.P1, calib.P2)):
            raise VslamError(f"{path}: the stereo rectification of this calibration is degenerate (not finite); "
                             "check K, D, R and T, or recalibrate")
        return calib
    rect = _rectification(doc["rectification"], path)
    return StereoCalibration(image_size, K1, D1, K2, D2, R, T, rect["R1"], rect["R2"], rect["P1"], rect["P2"],
                             rect["Q"], rms_px, extra)


def _rows(a: np.ndarray) -> list:
    """Nested list of Python floats (YAML-friendly) of an array."""
    return np.asarray(a, dtype=np.float64).tolist()


def write_calib_yaml(path: str | Path, calib: StereoCalibration) -> Path:
    """Write `calib` to `path` in the calib.yaml format (see the header comment in the file); returns the path."""
    import yaml

    rect_keys = ("R1", "R2", "P1", "P2") + (("Q",) if calib.Q is not None else ())
    doc = {
        "image_size": [int(calib.image_size[0]), int(calib.image_size[1])],
        "left": {"K": _rows(calib.K1), "D": _rows(np.ravel(calib.D1))},
        "right": {"K": _rows(calib.K2), "D": _rows(np.ravel(calib.D2))},
        "R": _rows(calib.R),
        "T": _rows(np.ravel(calib.T)),
        "rectification": {k: _rows(getattr(calib, k)) for k in rect_keys},
        "rms_px": float(calib.rms_px),
    }
    for k, v in calib.extra.items():
        doc.setdefault(k, v)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=200)
    path.write_text(_HEADER + text)
    return path
