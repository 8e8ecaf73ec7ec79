"""The blurred-saddle corner fit against the renderer's exact corners (oracle: boards_render's projections)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vslam.calibration.boards import Board, detect_board
from vslam.calibration.corner_refinement import edge_blur_px, fit_absorbed_excess, subpix
from vslam.calibration.saddle_fit import saddle_fit
from vslam.simulation.boards_render import Optics, default_rig, render_board_set

_SIZE = (640, 480)
_BOARD = Board(9, 6, 0.04)
_SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
_QUAD_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


@pytest.fixture(scope="module")
def images() -> list[tuple[np.ndarray, np.ndarray]]:
    """Four images (two stereo views, tilted 10-40 degrees) of a 9x6 board with ~30 px squares: blur 0.8 px,
    noise 2 grey levels, vignetting 0.25, with their exact corners (54, 2) px."""
    views = render_board_set(_BOARD, default_rig(_SIZE), 2, 30.0, Optics(0.8, 2.0, 0.25), seed=3)
    return [(img, truth) for v in views for img, truth in ((v.left, v.corners_left), (v.right, v.corners_right))]


def _error(corners: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Corners (N, 2) minus the truth, with a chessboard's corner order taken whichever way round it runs."""
    c = np.asarray(corners, np.float64).reshape(-1, 2)
    if np.linalg.norm(c[::-1] - truth, axis=1).mean() < np.linalg.norm(c - truth, axis=1).mean():
        c = c[::-1]
    return c - truth


def _board_xy() -> np.ndarray:
    return _BOARD.object_points()[:, :2].astype(np.float64)


def test_saddle_fit_beats_opencv_corners_against_truth(images) -> None:
    """From the sector detector's corners, the fit's mean error is well below each of OpenCV's three standard
    choices (cornerSubPix 5x5 / 11x11 after the quad detector, findChessboardCornersSB) on every image, and its
    error is not a bias smooth over the board (which calibrates fx and the baseline wrong, unseen by the fit)."""
    xy = _board_xy()
    for img, truth in images:
        _, quad = cv2.findChessboardCorners(img, _BOARD.inner_size, flags=_QUAD_FLAGS)
        _, sb = cv2.findChessboardCornersSB(img, _BOARD.inner_size, flags=_SB_FLAGS)
        sb = sb.reshape(-1, 2)
        fitted, ok = saddle_fit(img, sb, xy, edge_blur_px(img, sb, xy))
        assert ok.all()
        e = np.linalg.norm(_error(fitted, truth), axis=1).mean()
        opencv = [np.linalg.norm(_error(c, truth), axis=1).mean() for c in (subpix(img, quad, 5),
                                                                          subpix(img, quad, 11), sb)]
        assert e < 0.025 and e < 0.75 * min(opencv), (e, opencv)
        assert fit_absorbed_excess(truth + _error(fitted, truth), truth, xy, _SIZE) < 1.6


def test_detect_board_keeps_the_saddle_fit(images) -> None:
    """vslam's per-view choice keeps the fit's corners here: mean error below 0.75x OpenCV's best on each image
    (the previous choice among cornerSubPix windows and the sector detector reached about OpenCV's best)."""
    for img, truth in images:
        det = detect_board(img, _BOARD)
        assert det is not None and det.refinement["method"] == "saddle_fit"
        _, sb = cv2.findChessboardCornersSB(img, _BOARD.inner_size, flags=_SB_FLAGS)
        _, quad = cv2.findChessboardCorners(img, _BOARD.inner_size, flags=_QUAD_FLAGS)
        best = min(np.linalg.norm(_error(c, truth), axis=1).mean() for c in (subpix(img, quad, 5),
                                                                            subpix(img, quad, 11), sb))
        assert np.linalg.norm(_error(det.corners, truth), axis=1).mean() < 0.75 * best


def test_saddle_fit_recovers_an_oblique_blurred_corner_and_flags_one_off_the_image() -> None:
    """An analytic oblique checker (edges at 20 and 105 degrees through (40.3, 37.6), Gaussian edge sigma 1.3 px,
    sampled at pixel centres) is recovered to 2e-3 px from 0.6 px away; a corner whose disc leaves the image is
    kept where it started and flagged."""
    from scipy.special import erf

    c = np.array([40.3, 37.6])
    yy, xx = np.mgrid[0:80, 0:80].astype(np.float64)
    n1 = np.array([np.cos(np.radians(20)), np.sin(np.radians(20))])
    n2 = np.array([np.cos(np.radians(105)), np.sin(np.radians(105))])
    d1 = (xx - c[0]) * n1[0] + (yy - c[1]) * n1[1]
    d2 = (xx - c[0]) * n2[0] + (yy - c[1]) * n2[1]
    img = 128 + 90 * erf(d1 / (np.sqrt(2) * 1.3)) * erf(d2 / (np.sqrt(2) * 1.3))
    # Board axes: along line 1 (perpendicular to n1) and along line 2; neighbours 30 px away.
    a0, a1 = np.array([-n1[1], n1[0]]), np.array([-n2[1], n2[0]])
    start = np.array([c + [0.4, -0.45], [2.0, 2.0]])
    start = np.vstack([start[:1], start[:1] + 1e3 * a0, start[:1] + 1e3 * a1, start[1:]])
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]])
    # Only the first corner has neighbours (far off, so no neighbouring edge falls in its disc) and is inside.
    corners, ok = saddle_fit(img.astype(np.float32), start, xy, 1.0)
    assert ok[0] and np.linalg.norm(corners[0] - c) < 2e-3
    assert not ok[3] and np.array_equal(corners[3], start[3])
