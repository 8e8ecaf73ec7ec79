"""Checks of a calibration's views: how much of the image the boards covered, how tilted they were, which views'
corners were badly refined; each gives the numbers for report.json and a warning when the check fails."""

from __future__ import annotations

import cv2
import numpy as np

from vslam.calibration.boards import Board, Detection
from vslam.calibration.corner_refinement import BAD_FIT_PX

# Share of the image (cells of a 16x12 grid) that the boards' outlines must cover over all views of a camera:
# the distortion far from the covered part is extrapolated.
MIN_COVERAGE = 0.5
# Focal length is observed through the foreshortening of tilted boards: at least this many views tilted by at
# least TILT_DEG are wanted (Zhang's method degenerates with fronto-parallel boards only).
TILT_DEG = 15.0
MIN_TILTED_VIEWS = 3
_GRID = (16, 12)


def image_coverage(dets: list[Detection | None], image_size: tuple[int, int]) -> float:
    """Share (0..1) of the image's 16x12 cells whose centre lies inside the convex hull of some view's corners."""
    w, h = image_size
    mask = np.zeros((_GRID[1], _GRID[0]), np.uint8)
    scale = np.array([_GRID[0] / w, _GRID[1] / h], np.float64)
    for d in dets:
        if d is None or len(d) < 3:
            continue
        hull = cv2.convexHull((d.corners.astype(np.float64) * scale - 0.5).astype(np.float32))
        cv2.fillConvexPoly(mask, np.round(hull.reshape(-1, 2) * 16).astype(np.int32), 1, shift=4)
    return float(mask.mean())


def view_tilts_deg(board: Board, dets: list[Detection | None], K: np.ndarray, D: np.ndarray) -> list[float | None]:
    """Per view, the angle (deg) between the board's normal and the camera's optical axis (None: no board)."""
    obj = board.object_points().astype(np.float64)
    out: list[float | None] = []
    for d in dets:
        if d is None or len(d) < 4:
            out.append(None)
            continue
        ok, rvec, _ = cv2.solvePnP(obj[d.ids], d.corners.astype(np.float64), K, D)
        if not ok:
            out.append(None)
            continue
        n = cv2.Rodrigues(rvec)[0][:, 2]  # the board's z axis in the camera frame
        out.append(float(np.degrees(np.arccos(min(1.0, abs(float(n[2])))))))
    return out


def badly_refined(names: list[str], dets: list[Detection | None]) -> list[str]:
    """Names of views whose chosen corners scatter about the board fit by more than BAD_FIT_PX (or 3x the median)."""
    fits = {n: d.refinement.get("fit_rms_px") for n, d in zip(names, dets) if d is not None}
    vals = [v for v in fits.values() if v is not None and np.isfinite(v)]
    if not vals:
        return []
    limit = max(BAD_FIT_PX, 3.0 * float(np.median(vals)))
    return [n for n, v in fits.items() if v is not None and (not np.isfinite(v) or v > limit)]


def view_warnings(side: str, coverage: float, tilts: list[float | None], bad: list[str]) -> list[str]:
    """Warnings for one camera from its coverage, tilts and badly refined views."""
    out = []
    if coverage < MIN_COVERAGE:
        out.append(
            f"{side} camera: the boards cover only {coverage:.0%} of the image (want {MIN_COVERAGE:.0%}); the "
            "distortion is extrapolated outside: add views with the board near the image corners and edges"
        )
    t = [a for a in tilts if a is not None]
    n_tilted = sum(a >= TILT_DEG for a in t)
    if n_tilted < MIN_TILTED_VIEWS:
        out.append(
            f"{side} camera: only {n_tilted} views tilt the board by {TILT_DEG:.0f} deg or more (want "
            f"{MIN_TILTED_VIEWS}); the focal length is weakly observed: add views tilted 20-40 deg in different "
            "directions"
        )
    if bad:
        out.append(
            f"{side} camera: corners badly refined (they scatter more than {BAD_FIT_PX} px about the board) in "
            f"{', '.join(bad)}: blur, glare or a bent board; retake or remove them"
        )
    return out
