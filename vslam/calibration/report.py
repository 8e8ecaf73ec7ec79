"""Calibration report: report.json (per-view errors, flagged outliers, rectification check), rectified-pair image."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from vslam.calibration.boards import Board, Detection
from vslam.datasets.calib_yaml import StereoCalibration
from vslam.calibration.images import display_names
from vslam.calibration.stereo import OUTLIER_RULE, StereoResult, outlier_threshold
from vslam.calibration.view_checks import badly_refined, image_coverage, view_tilts_deg, view_warnings


def _r(x: float, nd: int = 4) -> float:
    """Rounded float for JSON."""
    return round(float(x), nd)


def _per_camera(names: list[str], views: list[int], errors: np.ndarray) -> tuple[dict[str, float], list[str], float]:
    """Per-image RMS dict, flagged image names and the flag threshold of one camera."""
    thr = outlier_threshold(errors)
    per = {names[i]: _r(e) for i, e in zip(views, errors)}
    flagged = [names[i] for i, e in zip(views, errors) if e > thr]
    return per, flagged, thr


def build_report(
    result: StereoResult, board: Board, pairs: list[tuple[Path, Path]], detected_left: list[bool],
    detected_right: list[bool], refine_intrinsics: bool, left: list[Detection | None] | None = None,
    right: list[Detection | None] | None = None,
) -> dict:
    """The report.json content: counts, RMS (px), baseline (m), rectified epipolar errors (px), per-view errors;
    with the detections also each view's corner refinement, tilt, the boards' image coverage and their warnings."""
    calib = result.calibration
    lnames, rnames = display_names(pairs)
    per_l, flag_l, thr_l = _per_camera(lnames, result.left_views, result.left.per_view_px)
    per_r, flag_r, thr_r = _per_camera(rnames, result.right_views, result.right.per_view_px)
    stereo_rms = np.sqrt(np.mean(result.per_view_stereo_px**2, axis=1))
    thr_s = outlier_threshold(stereo_rms)
    pair_names = [f"{lnames[i]}|{rnames[i]}" for i in result.used]
    per_pair = [
        {
            "pair": name,
            "left": lnames[i],
            "right": rnames[i],
            "stereo_left_px": _r(e[0]),
            "stereo_right_px": _r(e[1]),
            "stereo_px": _r(s),
            "rectified_vertical_error_mean_px": _r(v),
            "outlier": bool(s > thr_s),
        }
        for name, i, e, s, v in zip(pair_names, result.used, result.per_view_stereo_px, stereo_rms,
                                    result.rectified_vertical_error_px)
    ]
    vert = np.abs(result.rectified_errors_all_px)
    detected_both = [a and b for a, b in zip(detected_left, detected_right)]
    warnings = []
    if calib.rectified_baseline_m < 0:
        warnings.append(
            "the --right camera is to the LEFT of the --left camera (T_x > 0): disparities come out negative; "
            "swap --left and --right unless that is intended"
        )
    if abs(calib.P2[1, 3]) > abs(calib.P2[0, 3]):
        warnings.append("the rig is vertical (baseline mostly along y): rectified epipolar lines are columns")
    views: dict = {}
    if left is not None and right is not None:
        for side, names, dets, K, D in (("left", lnames, left, calib.K1, calib.D1),
                                        ("right", rnames, right, calib.K2, calib.D2)):
            cover = image_coverage(dets, calib.image_size)
            tilts = view_tilts_deg(board, dets, K, D)
            bad = badly_refined(names, dets)
            warnings += view_warnings(side, cover, tilts, bad)
            views[side] = {
                "image_coverage": _r(cover, 3),
                "views_tilted_15deg_or_more": int(sum(t is not None and t >= 15.0 for t in tilts)),
                "badly_refined": bad,
                "per_view": {
                    n: {**{k: v for k, v in d.refinement.items() if k != "candidates_fit_rms_px"},
                        "tilt_deg": None if t is None else _r(t, 2),
                        "candidates_fit_rms_px": d.refinement.get("candidates_fit_rms_px", {})}
                    for n, d, t in zip(names, dets, tilts) if d is not None
                },
            }
    return {
        "board": board.describe(),
        "square_m": board.square_m,
        "image_size": list(calib.image_size),
        "pairs_total": len(pairs),
        "pairs_detected": int(sum(detected_both)),
        "pairs_used": len(result.used),
        "left_detected": int(sum(detected_left)),
        "right_detected": int(sum(detected_right)),
        "not_detected": [lnames[i] for i, d in enumerate(detected_left) if not d]
        + [rnames[i] for i, d in enumerate(detected_right) if not d],
        "dropped_pairs": [f"{lnames[i]}|{rnames[i]}" for i in result.dropped],
        "intrinsics_refined_in_stereo": bool(refine_intrinsics),
        "rms_px": _r(calib.rms_px),
        "rms_left_px": _r(result.left.rms_px),
        "rms_right_px": _r(result.right.rms_px),
        "baseline_m": _r(calib.baseline_m, 6),
        "rectified_baseline_m": _r(calib.rectified_baseline_m, 6),
        "T_m": [_r(t, 6) for t in calib.T],
        "rotation_deg": _r(np.degrees(np.linalg.norm(cv2.Rodrigues(calib.R)[0])), 4),
        "fx_px": {"left": _r(calib.K1[0, 0], 3), "right": _r(calib.K2[0, 0], 3),
                  "rectified": _r(calib.P1[0, 0], 3)},
        "rectified_vertical_error_mean_px": _r(np.mean(vert)),
        "rectified_vertical_error_median_px": _r(np.median(vert)),
        "rectified_vertical_error_max_px": _r(np.max(vert)),
        "rectified_vertical_error_rms_px": _r(np.sqrt(np.mean(vert**2))),
        "outlier_rule": OUTLIER_RULE,
        "outlier_threshold_px": {"left": _r(thr_l), "right": _r(thr_r), "stereo": _r(thr_s)},
        "outliers": {
            "left": flag_l,
            "right": flag_r,
            "stereo": [p["pair"] for p in per_pair if p["outlier"]],
        },
        "per_view_left_px": per_l,
        "per_view_right_px": per_r,
        "per_pair": per_pair,
        "corner_refinement": "per view, the candidate whose corners fit the board best: cornerSubPix half "
        "windows 2 px .. 0.8 of the smallest corner spacing, the saddle model fit (saddle_fit; saddle_fit_wide "
        "on small squares under heavy blur: a disc of up to 6 fitted edge widths on the corners whose usual disc is "
        "narrower, kept when it holds), the sector detector's (kept if 1.6x better) or "
        "the ChArUco detector's corners; fit = homography + smooth distortion correction, residual RMS px",
        "views": views,
        "warnings": warnings,
    }


def write_report_json(path: Path, report: dict) -> Path:
    """Write the report dict as indented JSON; returns the path."""
    path = Path(path)
    path.write_text(json.dumps(report, indent=2) + "\n")
    return path


def rectified_pair_image(
    calib: StereoCalibration, left: np.ndarray, right: np.ndarray, step_px: int = 32
) -> np.ndarray:
    """Side-by-side BGR image of a rectified grey pair with horizontal lines every `step_px` rows (epipolar check)."""
    size = tuple(int(v) for v in calib.image_size)
    rect = []
    for img, K, D, Rr, P in ((left, calib.K1, calib.D1, calib.R1, calib.P1), (right, calib.K2, calib.D2, calib.R2,
                                                                               calib.P2)):
        mx, my = cv2.initUndistortRectifyMap(K, D, Rr, P, size, cv2.CV_32FC1)
        rect.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR))
    pair = cv2.cvtColor(np.hstack(rect), cv2.COLOR_GRAY2BGR)
    colours = [(0, 200, 0), (0, 0, 230), (230, 120, 0)]
    for k, y in enumerate(range(step_px // 2, pair.shape[0], step_px)):
        cv2.line(pair, (0, y), (pair.shape[1] - 1, y), colours[k % len(colours)], 1, cv2.LINE_AA)
    cv2.line(pair, (size[0], 0), (size[0], pair.shape[0] - 1), (255, 255, 255), 1)
    return pair


def write_rectified_pair(path: Path, calib: StereoCalibration, left: np.ndarray, right: np.ndarray) -> Path:
    """Write the rectified-pair check image (PNG); returns the path."""
    path = Path(path)
    cv2.imwrite(str(path), rectified_pair_image(calib, left, right))
    return path
