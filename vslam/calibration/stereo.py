"""Stereo rig calibration from board detections: per-camera intrinsics, stereo extrinsics, rectification, errors."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vslam.calibration.boards import MIN_CHARUCO_CORNERS, Board, Detection, align_corner_order
from vslam.datasets.calib_yaml import StereoCalibration
from vslam.errors import VslamError

_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-7)
MIN_PAIRS = 5


@dataclass
class MonoResult:
    """One camera's intrinsics K (3x3, px), distortion D (5,), RMS and per-view RMS reprojection errors in px."""

    K: np.ndarray
    D: np.ndarray
    rms_px: float
    per_view_px: np.ndarray


@dataclass
class StereoResult:
    """A stereo calibration with its per-pair errors (px) and which pairs (indices into the input) it used."""

    calibration: StereoCalibration
    left: MonoResult
    right: MonoResult
    used: list[int]  # pair indices used for the stereo solution (both boards found, not dropped)
    dropped: list[int]  # pair indices dropped as the worst by --drop-worst
    left_views: list[int]  # image indices used for the left intrinsics
    right_views: list[int]
    per_view_stereo_px: np.ndarray  # (len(used), 2): left/right RMS in the stereo solution
    rectified_vertical_error_px: np.ndarray  # (len(used),) mean |y_left - y_right| after rectification
    rectified_errors_all_px: np.ndarray  # every common corner of the used pairs, signed, px


def calibrate_camera(obj: list[np.ndarray], img: list[np.ndarray], image_size: tuple[int, int]) -> MonoResult:
    """Intrinsics of one camera from board views: object points (N_i, 3) metres and pixels (N_i, 2) per view."""
    if any(len(o) < 4 for o in obj):
        raise VslamError("a board view has fewer than 4 corners; cannot calibrate")
    try:
        rms, K, D, _, _, _, _, per_view = cv2.calibrateCameraExtended(
            [o.reshape(-1, 1, 3) for o in obj], [p.reshape(-1, 1, 2) for p in img], tuple(image_size), None, None,
            flags=0, criteria=_CRITERIA,
        )
    except cv2.error as exc:
        raise VslamError(
            f"camera calibration failed on {len(obj)} board views ({str(exc).strip().splitlines()[-1]}); "
            "take more views with the board tilted in different directions"
        ) from None
    return MonoResult(K, np.ravel(D)[:5].copy(), float(rms), np.ravel(per_view).astype(np.float64))


def common_corners(
    board: Board, left: Detection, right: Detection
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Object points (M, 3) and left/right pixels (M, 2) of the corners seen in both images of a pair."""
    right = align_corner_order(left, right, board)
    ids, il, ir = np.intersect1d(left.ids, right.ids, return_indices=True)
    return board.object_points()[ids], left.corners[il], right.corners[ir]


def rectified_vertical_errors(calib: StereoCalibration, pl: np.ndarray, pr: np.ndarray) -> np.ndarray:
    """Signed epipolar errors (M,) in px of matching distorted left/right pixels (M, 2) after rectification."""
    ql = cv2.undistortPoints(pl.reshape(-1, 1, 2).astype(np.float64), calib.K1, calib.D1, R=calib.R1, P=calib.P1)
    qr = cv2.undistortPoints(pr.reshape(-1, 1, 2).astype(np.float64), calib.K2, calib.D2, R=calib.R2, P=calib.P2)
    # A vertical rig (stereoRectify puts the baseline along y) has its epipolar lines along x instead.
    axis = 0 if abs(calib.P2[1, 3]) > abs(calib.P2[0, 3]) else 1
    return (ql[:, 0, axis] - qr[:, 0, axis]).astype(np.float64)


def _solve(
    board: Board, left: list[Detection | None], right: list[Detection | None], views: list[int],
    stereo: list[int], image_size: tuple[int, int], refine_intrinsics: bool,
) -> tuple[StereoCalibration, MonoResult, MonoResult, list[int], list[int], np.ndarray]:
    """One calibration pass: intrinsics from every detection among `views`, extrinsics from the `stereo` pairs."""
    obj_pts = board.object_points()
    # Views where only one camera saw the board still constrain that camera's intrinsics (often the image corners).
    lv = [i for i in views if left[i] is not None]
    rv = [i for i in views if right[i] is not None]
    mono_l = calibrate_camera([obj_pts[left[i].ids] for i in lv], [left[i].corners for i in lv], image_size)
    mono_r = calibrate_camera([obj_pts[right[i].ids] for i in rv], [right[i].corners for i in rv], image_size)
    obj, pl, pr = [], [], []
    for i in stereo:
        o, a, b = common_corners(board, left[i], right[i])
        obj.append(o.reshape(-1, 1, 3))
        pl.append(a.reshape(-1, 1, 2))
        pr.append(b.reshape(-1, 1, 2))
    flags = cv2.CALIB_USE_INTRINSIC_GUESS if refine_intrinsics else cv2.CALIB_FIX_INTRINSIC
    try:
        out = cv2.stereoCalibrateExtended(
            obj, pl, pr, mono_l.K.copy(), mono_l.D.copy(), mono_r.K.copy(), mono_r.D.copy(), tuple(image_size),
            None, None, flags=flags, criteria=_CRITERIA,
        )
    except cv2.error as exc:
        raise VslamError(
            f"stereo calibration failed on {len(obj)} pairs ({str(exc).strip().splitlines()[-1]}); check that the "
            "left and right images of each pair were taken at the same instant"
        ) from None
    rms, K1, D1, K2, D2, R, T = out[:7]
    per_view = np.asarray(out[-1], np.float64).reshape(-1, 2)
    D1, D2 = np.ravel(D1)[:5], np.ravel(D2)[:5]
    calib = StereoCalibration.from_extrinsics(image_size, K1, D1, K2, D2, R, T, float(rms))
    return calib, mono_l, mono_r, lv, rv, per_view


def stereo_pairs(board: Board, left: list[Detection | None], right: list[Detection | None]) -> list[int]:
    """Indices of pairs where the board was found in both images (with enough common corners)."""
    out = []
    for i, (a, b) in enumerate(zip(left, right)):
        if a is not None and b is not None:
            n = len(np.intersect1d(a.ids, b.ids))
            if n >= (MIN_CHARUCO_CORNERS if board.charuco else 4):
                out.append(i)
    return out


def calibrate_stereo(
    board: Board, left: list[Detection | None], right: list[Detection | None], image_size: tuple[int, int],
    refine_intrinsics: bool = False, drop_worst: int = 0, min_pairs: int = MIN_PAIRS,
) -> StereoResult:
    """Calibrate a rig from per-pair detections (None = board not found): intrinsics per camera, then R, T.

    The stereo step keeps the intrinsics fixed (CALIB_FIX_INTRINSIC) unless `refine_intrinsics`. With
    `drop_worst` = K > 0 the K pairs with the largest stereo reprojection error are removed and everything is
    solved again from the rest.
    """
    if len(left) != len(right):
        raise VslamError(f"{len(left)} left but {len(right)} right detections; they must pair up one to one")
    pairs = stereo_pairs(board, left, right)
    if len(pairs) - max(drop_worst, 0) < min_pairs:
        raise VslamError(
            f"only {len(pairs)} stereo pairs with the board found in both images"
            + (f" ({drop_worst} to drop with --drop-worst)" if drop_worst > 0 else "")
            + f"; need at least {min_pairs}: take more pictures of the board seen by both cameras"
        )
    views = list(range(len(left)))
    calib, ml, mr, lv, rv, per_view = _solve(board, left, right, views, pairs, image_size, refine_intrinsics)
    dropped: list[int] = []
    if drop_worst > 0:
        stereo_err = np.sqrt(np.mean(per_view**2, axis=1))
        worst = np.argsort(-stereo_err, kind="stable")[:drop_worst]
        dropped = sorted(pairs[k] for k in worst)
        pairs = [i for i in pairs if i not in dropped]
        views = [i for i in views if i not in dropped]
        calib, ml, mr, lv, rv, per_view = _solve(board, left, right, views, pairs, image_size, refine_intrinsics)
    errs, per_pair = [], []
    for i in pairs:
        _, a, b = common_corners(board, left[i], right[i])
        e = rectified_vertical_errors(calib, a, b)
        errs.append(e)
        per_pair.append(float(np.mean(np.abs(e))))
    return StereoResult(calib, ml, mr, pairs, dropped, lv, rv, per_view, np.array(per_pair), np.concatenate(errs))


OUTLIER_RULE = "error > max(median + 3 * 1.4826 * MAD, 1.5 * median)"


def outlier_threshold(errors: np.ndarray) -> float:
    """Per-view error (px) above which a view is flagged: OUTLIER_RULE, a robust 3-sigma with a 1.5x-median floor."""
    e = np.asarray(errors, np.float64)
    if e.size == 0:
        return float("inf")
    med = float(np.median(e))
    sigma = 1.4826 * float(np.median(np.abs(e - med)))  # MAD scaled to a Gaussian sigma
    # The floor keeps a tight set (tiny MAD) from flagging views that are only slightly worse than the rest.
    return max(med + 3.0 * sigma, 1.5 * med)
