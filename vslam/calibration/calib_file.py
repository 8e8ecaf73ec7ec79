"""KITTI calibration files for stereo rigs: writing/reading calib.txt (rectified P0/P1) and converting a KITTI raw
calib_cam_to_cam.txt into a `StereoCalibration`.

calib.yaml, vslam's own format, lives in the input layer (`vslam.datasets.calib_yaml`); its names are re-exported
here for callers that still import them from this module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.datasets.calib_yaml import StereoCalibration
from vslam.datasets.kitti_odometry import read_kitti_calib
from vslam.datasets.kitti_raw import calib_vector

__all__ = [
    "write_kitti_calib_txt",
    "read_kitti_calib_txt",
    "read_kitti_cam_to_cam",
]


def write_kitti_calib_txt(path: Path, calib: StereoCalibration) -> Path:
    """KITTI odometry calib.txt of the rectified pair: lines P0: and P1: with 12 row-major numbers each."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"P{i}: " + " ".join(f"{v:.12e}" for v in np.ravel(P)) for i, P in enumerate((calib.P1, calib.P2))]
    path.write_text("\n".join(lines) + "\n")
    return path


def read_kitti_calib_txt(path: Path) -> dict[str, np.ndarray]:
    """{'P0': 3x4, 'P1': 3x4, ...}: every row of 12 numbers of a KITTI calib.txt, as a 3x4 projection (px)."""
    return {k: v.reshape(3, 4) for k, v in read_kitti_calib(Path(path)).items() if v.size == 12}


def read_kitti_cam_to_cam(path: Path, left: str = "00", right: str = "01") -> StereoCalibration:
    """StereoCalibration of two cameras of a KITTI raw calib_cam_to_cam.txt (unrectified K_xx, D_xx, R_xx, T_xx).

    KITTI's R_xx, T_xx map camera-00 coordinates into camera xx (x_xx = R_xx x_00 + T_xx), so the left->right
    extrinsics are R = R_r R_l^T, T = T_r - R T_l. Rectification is recomputed with cv2.stereoRectify at the raw
    image size (KITTI's own P_rect_xx crop the images to S_rect_xx instead).
    """
    path = Path(path)
    rows = read_kitti_calib(path)

    def row(key: str, size: int) -> np.ndarray:
        return calib_vector(rows, key, size, path)

    size = row(f"S_{left}", 2)
    K1, D1 = row(f"K_{left}", 9).reshape(3, 3), row(f"D_{left}", 5)
    K2, D2 = row(f"K_{right}", 9).reshape(3, 3), row(f"D_{right}", 5)
    Rl, Tl = row(f"R_{left}", 9).reshape(3, 3), row(f"T_{left}", 3)
    Rr, Tr = row(f"R_{right}", 9).reshape(3, 3), row(f"T_{right}", 3)
    R = Rr @ Rl.T
    T = Tr - R @ Tl
    return StereoCalibration.from_extrinsics((int(size[0]), int(size[1])), K1, D1, K2, D2, R, T)
