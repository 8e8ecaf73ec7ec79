"""Stereo calibration files: calib.yaml (our format, read by the folder loader), KITTI calib.txt, KITTI cam_to_cam."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from vslam.errors import VslamError

_HEADER = """\
# Stereo calibration written by vslam.
# Pixels, metres. K: 3x3 intrinsics; D: [k1, k2, p1, p2, k3] (OpenCV plumb-bob model).
# Extrinsics as cv2.stereoCalibrate: x_right = R @ x_left + T (points in the left / right camera frames).
# rectification: cv2.stereoRectify(alpha=0, CALIB_ZERO_DISPARITY) of image_size: R1/R2 rotate the left/right
# camera into the rectified frames, P1/P2 project from them; P2[0][3] = -fx * baseline.
"""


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
    Q: np.ndarray
    rms_px: float
    extra: dict = field(default_factory=dict)

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres in metres."""
        return float(np.linalg.norm(self.T))

    @property
    def rectified_baseline_m(self) -> float:
        """Signed rectified baseline -P2[0,3]/P2[0,0] in metres (positive when the right camera is on the right)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])


def rectify(
    image_size: tuple[int, int], K1: np.ndarray, D1: np.ndarray, K2: np.ndarray, D2: np.ndarray, R: np.ndarray,
    T: np.ndarray,
) -> dict[str, np.ndarray]:
    """R1, R2, P1, P2, Q of cv2.stereoRectify (alpha=0: only valid pixels, CALIB_ZERO_DISPARITY), same image size."""
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        K1, D1, K2, D2, tuple(int(v) for v in image_size), R, np.asarray(T, np.float64).reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )
    return {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q}


def _rows(a: np.ndarray) -> list:
    """Nested list of Python floats (YAML-friendly) of an array."""
    return np.asarray(a, dtype=np.float64).tolist()


def write_calib_yaml(path: Path, calib: StereoCalibration) -> Path:
    """Write `calib` to `path` in the calib.yaml format (see the header comment in the file); returns the path."""
    doc = {
        "image_size": [int(calib.image_size[0]), int(calib.image_size[1])],
        "left": {"K": _rows(calib.K1), "D": _rows(np.ravel(calib.D1)[:5])},
        "right": {"K": _rows(calib.K2), "D": _rows(np.ravel(calib.D2)[:5])},
        "R": _rows(calib.R),
        "T": _rows(np.ravel(calib.T)),
        "rectification": {k: _rows(getattr(calib, k)) for k in ("R1", "R2", "P1", "P2", "Q")},
        "rms_px": float(calib.rms_px),
    }
    for k, v in calib.extra.items():
        doc.setdefault(k, v)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=200)
    path.write_text(_HEADER + text)
    return path


def _matrix(doc: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    """doc[key] as a float64 array of `shape`, else a VslamError naming the file and key."""
    if key not in doc:
        raise VslamError(f"{path}: key '{key}' missing; a calib.yaml needs it (see calib/README.md)")
    try:
        a = np.asarray(doc[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise VslamError(f"{path}: '{key}' is not a numeric matrix ({exc})") from None
    if a.size != int(np.prod(shape)):
        raise VslamError(f"{path}: '{key}' has {a.size} numbers, expected {'x'.join(map(str, shape))}")
    return a.reshape(shape)


def read_calib_yaml(path: Path) -> StereoCalibration:
    """Read a calib.yaml; the rectification block is recomputed with cv2.stereoRectify when absent."""
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: calibration file not found; run `vslam calibrate ... -o DIR` to make one")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise VslamError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(doc, dict):
        raise VslamError(f"{path}: expected a YAML mapping with image_size, left, right, R, T (see calib/README.md)")
    size = _matrix(doc, "image_size", (2,), path)
    cams = []
    for side in ("left", "right"):
        if not isinstance(doc.get(side), dict):
            raise VslamError(f"{path}: '{side}' must be a mapping with K (3x3) and D (5 numbers)")
        K = _matrix(doc[side], "K", (3, 3), path)
        D = np.asarray(doc[side].get("D", [0.0] * 5), dtype=np.float64).ravel()
        cams += [K, D]
    R = _matrix(doc, "R", (3, 3), path)
    T = _matrix(doc, "T", (3,), path)
    if abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise VslamError(f"{path}: 'R' is not a rotation matrix (det {np.linalg.det(R):.4f})")
    image_size = (int(size[0]), int(size[1]))
    rect_doc = doc.get("rectification")
    if isinstance(rect_doc, dict):
        shapes = {"R1": (3, 3), "R2": (3, 3), "P1": (3, 4), "P2": (3, 4), "Q": (4, 4)}
        rect = {k: _matrix(rect_doc, k, s, path) for k, s in shapes.items()}
    else:
        rect = rectify(image_size, cams[0], cams[1], cams[2], cams[3], R, T)
    known = {"image_size", "left", "right", "R", "T", "rectification", "rms_px"}
    extra = {k: v for k, v in doc.items() if k not in known}
    return StereoCalibration(image_size, cams[0], cams[1], cams[2], cams[3], R, T, rect["R1"], rect["R2"],
                             rect["P1"], rect["P2"], rect["Q"], float(doc.get("rms_px", float("nan"))), extra)


def write_kitti_calib_txt(path: Path, calib: StereoCalibration) -> Path:
    """KITTI odometry calib.txt of the rectified pair: lines P0: and P1: with 12 row-major numbers each."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"P{i}: " + " ".join(f"{v:.12e}" for v in np.ravel(P)) for i, P in enumerate((calib.P1, calib.P2))]
    path.write_text("\n".join(lines) + "\n")
    return path


def read_kitti_calib_txt(path: Path) -> dict[str, np.ndarray]:
    """{'P0': 3x4, 'P1': 3x4, ...} from a KITTI calib.txt."""
    out: dict[str, np.ndarray] = {}
    for line in Path(path).read_text().splitlines():
        key, _, rest = line.partition(":")
        vals = rest.split()
        if len(vals) == 12:
            out[key.strip()] = np.array(vals, dtype=np.float64).reshape(3, 4)
    return out


def read_kitti_cam_to_cam(path: Path, left: str = "00", right: str = "01") -> StereoCalibration:
    """StereoCalibration of two cameras of a KITTI raw calib_cam_to_cam.txt (unrectified K_xx, D_xx, R_xx, T_xx).

    KITTI's R_xx, T_xx map camera-00 coordinates into camera xx (x_xx = R_xx x_00 + T_xx), so the left->right
    extrinsics are R = R_r R_l^T, T = T_r - R T_l. Rectification is recomputed with cv2.stereoRectify at the raw
    image size (KITTI's own P_rect_xx crop the images to S_rect_xx instead).
    """
    path = Path(path)
    vals: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        try:
            vals[key.strip()] = np.array(rest.split(), dtype=np.float64)
        except ValueError:
            continue  # calib_time is a date
    try:
        size = vals[f"S_{left}"]
        K1, D1 = vals[f"K_{left}"].reshape(3, 3), vals[f"D_{left}"]
        K2, D2 = vals[f"K_{right}"].reshape(3, 3), vals[f"D_{right}"]
        Rl, Tl = vals[f"R_{left}"].reshape(3, 3), vals[f"T_{left}"]
        Rr, Tr = vals[f"R_{right}"].reshape(3, 3), vals[f"T_{right}"]
    except KeyError as exc:
        raise VslamError(f"{path}: {exc.args[0]} missing; expected a KITTI raw calib_cam_to_cam.txt") from None
    R = Rr @ Rl.T
    T = Tr - R @ Tl
    image_size = (int(size[0]), int(size[1]))
    rect = rectify(image_size, K1, D1, K2, D2, R, T)
    return StereoCalibration(image_size, K1, D1, K2, D2, R, T, rect["R1"], rect["R2"], rect["P1"], rect["P2"],
                             rect["Q"], float("nan"))
