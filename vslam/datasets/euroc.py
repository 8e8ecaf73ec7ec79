"""EuRoC MAV layout: <seq>/mav0/cam0, cam1 with sensor.yaml (T_BS, intrinsics, radial-tangential distortion,
resolution) and data.csv (timestamp_ns, filename) of images in data/.

Stereo rectification comes from the two T_BS (cv2.stereoRectify, alpha=0, zero disparity), with the undistort-
rectify maps built once. Left and right images are paired by timestamp (within 1 ms; unpaired images are
skipped). Timestamps are absolute seconds (ns * 1e-9, the clock of EuRoC and TUM ground-truth files).
Ground truth, from `gt` or else mav0/state_groundtruth_estimate0/data.csv when present: a EuRoC csv holds body
poses T_w_B (as the dataset ships them) and is converted with cam0's T_BS; a TUM or KITTI file holds cam0 poses
T_w_c0. Poses are then given for the rectified left camera, T_w_c0 · [R1^T | 0]. A TUM/EuRoC file is associated
to frames by nearest timestamp within 10 ms; frames without a match are left out of `ground_truth`, which
carries the frame timestamps (`ground_truth_frames` holds their frame indices).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.datasets.base import (
    ImagePairSequence,
    check_increasing,
    first_image,
    read_text,
    read_yaml,
    require_dir,
    require_file,
)
from vslam.datasets.ground_truth import ground_truth_for_frames
from vslam.datasets.rectify import StereoRectifier, stereo_rectify
from vslam.errors import VslamError
from vslam.geometry.camera import StereoCamera
from vslam.trajectory.core import Trajectory
from vslam.trajectory.sync import nearest_stamps

PAIR_TOLERANCE_NS = 1_000_000


def camera_params(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """(K 3x3, D (4,) or (5,) radial-tangential, T_B_S 4x4 body-from-sensor, (width, height)) of a sensor.yaml."""
    data = read_yaml(path, "EuRoC camera sensor.yaml")
    try:
        T_BS = np.asarray(data["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
        fu, fv, cu, cv = (float(x) for x in data["intrinsics"])
        D = np.asarray(data["distortion_coefficients"], dtype=np.float64).reshape(-1)
        width, height = (int(x) for x in data["resolution"])
    except (KeyError, TypeError, ValueError, OverflowError, IndexError) as exc:
        raise VslamError(
            f"{path}: missing or malformed entry ({str(exc)[:60]}); a EuRoC sensor.yaml needs T_BS (4x4 data), "
            "intrinsics [fu, fv, cu, cv], distortion_coefficients and resolution [w, h]"
        ) from None
    if not (np.all(np.isfinite(T_BS)) and np.all(np.isfinite(D)) and np.isfinite([fu, fv, cu, cv]).all()):
        raise VslamError(f"{path}: T_BS, intrinsics or distortion_coefficients hold NaN or infinite numbers; restore "
                         "the dataset's sensor.yaml")
    if not (fu > 0 and fv > 0 and width > 0 and height > 0):
        raise VslamError(f"{path}: focal lengths fu, fv ({fu:g}, {fv:g}) and resolution ({width}x{height}) must be "
                         "positive; restore the dataset's sensor.yaml")
    if not (0 < cu < width and 0 < cv < height):
        raise VslamError(f"{path}: principal point ({cu:g}, {cv:g}) px lies outside the {width}x{height} image; "
                         "restore the dataset's sensor.yaml")
    R = T_BS[:3, :3]
    if not (np.allclose(T_BS[3], [0, 0, 0, 1]) and np.allclose(R @ R.T, np.eye(3), atol=1e-3)
            and abs(np.linalg.det(R) - 1) < 1e-3):
        raise VslamError(f"{path}: T_BS is not a rigid transform (rotation and translation, last row 0 0 0 1); "
                         "restore the dataset's sensor.yaml")
    model = str(data.get("distortion_model", "radial-tangential"))
    if model not in ("radial-tangential", "radtan", "plumb_bob") or D.size not in (4, 5, 8):
        raise VslamError(
            f"{path}: distortion model {model!r} with {D.size} coefficients is not supported; "
            "use radial-tangential [k1, k2, p1, p2]"
        )
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return K, D, T_BS, (width, height)


def read_image_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """(timestamps in ns (N,) int64, file names) from a EuRoC camera data.csv."""
    require_file(path, "EuRoC camera image list data.csv")
    stamps, names = [], []
    for lineno, line in enumerate(read_text(path, "EuRoC camera image list data.csv").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p.strip() for p in s.split(",")]
        try:
            stamps.append(int(parts[0]))
            names.append(parts[1])
        except (ValueError, IndexError):
            raise VslamError(f"{path}:{lineno}: expected 'timestamp_ns,filename', found {s[:60]!r}") from None
        if not (0 <= stamps[-1] < 2**63) or not names[-1]:
            raise VslamError(f"{path}:{lineno}: expected 'timestamp_ns,filename' with a non-negative 64-bit "
                             f"timestamp and a file name, found {s[:60]!r}")
    if not stamps:
        raise VslamError(f"{path}: lists no images; restore the dataset's data.csv")
    t = np.array(stamps, dtype=np.int64)
    check_increasing(t.astype(np.float64), path)
    return t, names


def pair_by_timestamp(t_left: np.ndarray, t_right: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_left, i_right): each left stamp with its nearest right stamp within tol_ns, each right used once."""
    i_left, i_right = nearest_stamps(t_left, t_right, tol_ns)
    _, first = np.unique(i_right, return_index=True)
    keep = np.sort(first)
    return i_left[keep], i_right[keep]


def _find_mav0(path: Path) -> Path:
    """The mav0 folder from the sequence folder or mav0 itself."""
    if (path / "mav0").is_dir():
        return path / "mav0"
    if (path / "cam0").is_dir():
        return path
    raise VslamError(f"{path}: not a EuRoC sequence (no mav0/ or cam0/ folder); check the path")


class Euroc(ImagePairSequence):
    """A EuRoC MAV sequence folder (holding mav0/) or its mav0/ folder; raw images rectified on load."""

    format = "euroc"

    def __init__(self, path: str | Path, gt: str | Path | None = None) -> None:
        self.path = require_dir(Path(path), "EuRoC sequence")
        mav0 = _find_mav0(self.path)
        cams = [require_dir(mav0 / c, "EuRoC camera folder") for c in ("cam0", "cam1")]
        params = [camera_params(c / "sensor.yaml") for c in cams]
        (K0, D0, T_B_c0, size0), (K1, D1, T_B_c1, size1) = params
        if size0 != size1:
            raise VslamError(
                f"{cams[1] / 'sensor.yaml'}: resolution {size1} differs from cam0's {size0}; both cameras need the same size"
            )
        # x_c1 = R x_c0 + T, the OpenCV stereoCalibrate convention.
        T_c1_c0 = np.linalg.inv(T_B_c1) @ T_B_c0
        rect = stereo_rectify(K0, D0, K1, D1, T_c1_c0[:3, :3], T_c1_c0[:3, 3], size0)
        src = f"{cams[0] / 'sensor.yaml'} and {cams[1] / 'sensor.yaml'}"
        self._rectifier = StereoRectifier(K0, D0, K1, D1, rect, size0, size0, src)
        fx = float(rect.P1[0, 0])
        baseline = float(-rect.P2[0, 3] / rect.P2[0, 0])
        if not baseline > 0:
            raise VslamError(f"{src}: stereo baseline {baseline:.6g} m is not positive; cam1 must be right of cam0")
        self.camera = StereoCamera(fx, float(rect.P1[1, 1]), float(rect.P1[0, 2]), float(rect.P1[1, 2]), baseline,
                                   size0[0], size0[1])
        self.R_rect_left = rect.R1

        (t0, n0), (t1, n1) = (read_image_list(c / "data.csv") for c in cams)
        i0, i1 = pair_by_timestamp(t0, t1, PAIR_TOLERANCE_NS)
        if len(i0) == 0:
            raise VslamError(
                f"{cams[0] / 'data.csv'} and {cams[1] / 'data.csv'}: no left and right images share a timestamp "
                f"(within {PAIR_TOLERANCE_NS / 1e6:g} ms); use the two cameras of one recording"
            )
        # An image listed in data.csv but missing on disk is a damaged frame, skipped when read.
        self._left = [cams[0] / "data" / n0[i] for i in i0]
        self._right = [cams[1] / "data" / n1[i] for i in i1]
        self.timestamps_ns = t0[i0]
        self._times = self.timestamps_ns.astype(np.float64) * 1e-9
        self._shape = (size0[1], size0[0])
        first = first_image([p if p.is_file() else None for p in self._left])
        if first.shape != self._shape:
            raise VslamError(
                f"{cams[0] / 'data'}: images are {first.shape[1]}x{first.shape[0]} but {cams[0] / 'sensor.yaml'} has "
                f"resolution {size0[0]}x{size0[1]}; use the sensor.yaml of this camera"
            )
        self.T_B_c0 = T_B_c0

        if gt is None and (mav0 / "state_groundtruth_estimate0" / "data.csv").is_file():
            gt = mav0 / "state_groundtruth_estimate0" / "data.csv"
        if gt is not None:
            traj, frames, fmt = ground_truth_for_frames(gt, self._times)
            T_c0_rect = np.eye(4)
            T_c0_rect[:3, :3] = rect.R1.T
            poses = traj.poses @ (T_B_c0 @ T_c0_rect if fmt == "euroc" else T_c0_rect)
            self.ground_truth = Trajectory(traj.timestamps, poses)
            self.ground_truth_frames = frames
