"""The wide-disc saddle fit for small squares under heavy blur, against the renderer's exact corners (oracle:
boards_render's projections of the board corners)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vslam.calibration.boards import Board, detect_board
from vslam.calibration.corner_refinement import WIDE_DISC_MAX_WIDTHS, board_fit, edge_blur_px
from vslam.calibration.saddle_fit import RADIUS_FRACTION, WIDE_RADIUS_FRACTION, saddle_fit, saddle_fit_with_width
from vslam.simulation.boards_render import (
    Optics, board_for_square_px, default_rig, render_board_set, render_board_view, sample_board_poses,
)

_SIZE = (640, 480)
_BOARD = Board(9, 6, 0.02)
_SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


def _in_truth_order(corners: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Chessboard corners (N, 2) float64 in the truth's order (a board may be listed either way round)."""
    c = np.asarray(corners, np.float64).reshape(-1, 2)
    return c[::-1] if np.linalg.norm(c[::-1] - truth, axis=1).mean() < np.linalg.norm(c - truth, axis=1).mean() else c


@pytest.fixture(scope="module")
def images() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Four images (two stereo views) of a 9x6 board with ~12 px squares under blur 2.5 px, noise 4, vignetting
    0.25: (image, exact corners (54, 2) px, the sector detector's corners in the same order)."""
    views = render_board_set(_BOARD, default_rig(_SIZE), 2, 12.0, Optics(2.5, 4.0, 0.25), seed=5)
    out = []
    for v in views:
        for img, truth in ((v.left, v.corners_left), (v.right, v.corners_right)):
            ok, sb = cv2.findChessboardCornersSB(img, _BOARD.inner_size, flags=_SB_FLAGS)
            assert ok
            out.append((img, truth, _in_truth_order(sb, truth)))
    return out


def _xy() -> np.ndarray:
    return _BOARD.object_points()[:, :2].astype(np.float64)


def _border() -> np.ndarray:
    cols, rows = _BOARD.inner_size
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    return (g[:, 0] == 0) | (g[:, 1] == 0) | (g[:, 0] == cols - 1) | (g[:, 1] == rows - 1)


def test_wide_disc_beats_the_usual_disc_and_the_sector_detector(images) -> None:
    """From the board fit of the sector detector's corners, the wide disc's mean error is below half the usual
    disc's (which sees too little of a saddle blurred by 2.5 px) on every image, and below 0.7x the sector
    detector's over the four (measured 0.025-0.048 against 0.078-0.097 px and 0.15-0.21 px)."""
    xy = _xy()
    wide_e, sb_e = [], []
    for img, truth, sb in images:
        blur = edge_blur_px(img, sb, xy)
        wide, ok = saddle_fit(img, board_fit(sb, xy, _SIZE)[0], xy, blur, WIDE_RADIUS_FRACTION)
        usual, _ = saddle_fit(img, sb, xy, blur, RADIUS_FRACTION)
        e = np.linalg.norm(wide - truth, axis=1).mean()
        assert ok.all() and e < 0.5 * np.linalg.norm(usual - truth, axis=1).mean()
        wide_e.append(e)
        sb_e.append(np.linalg.norm(sb - truth, axis=1).mean())
    assert np.mean(wide_e) < 0.7 * np.mean(sb_e), (wide_e, sb_e)


def test_board_end_model_keeps_the_border_corners(images) -> None:
    """A wide disc at the board's edge sees the last square end in white paper: modelled, the border corners err
    less than half what they err with the checker carried on past the board (0.02-0.06 against 0.35 px)."""
    xy, border = _xy(), _border()
    for img, truth, sb in images:
        start = board_fit(sb, xy, _SIZE)[0]
        blur = edge_blur_px(img, sb, xy)
        ends, _ = saddle_fit(img, start, xy, blur, WIDE_RADIUS_FRACTION)
        no_ends, _ = saddle_fit(img, start, xy, blur, WIDE_RADIUS_FRACTION, board_ends=False)
        e_ends = np.linalg.norm(ends - truth, axis=1)[border].mean()
        assert e_ends < 0.5 * np.linalg.norm(no_ends - truth, axis=1)[border].mean()
        assert e_ends < 0.1


def test_detect_board_keeps_the_wide_fit_on_small_blurred_squares(images) -> None:
    """vslam's per-view choice takes the wide fit here, not the sector detector's smoothly biased corners: mean
    error below 0.75x the sector detector's on every image."""
    for img, truth, sb in images:
        det = detect_board(img, _BOARD)
        assert det is not None and det.refinement["method"] == "saddle_fit_wide"
        e = np.linalg.norm(_in_truth_order(det.corners, truth) - truth, axis=1).mean()
        assert e < 0.75 * np.linalg.norm(sb - truth, axis=1).mean()


def test_fitted_edge_width_reads_the_blur(images) -> None:
    """The usual fit's own edge width reads the renderer's blur (sigma 2.5 px; measured 2.50-2.62) where
    edge_blur_px's profiles between 12 px corners read low (1.6-1.9): the wide disc's trigger and cap use it."""
    xy = _xy()
    for img, _, sb in images:
        blur = edge_blur_px(img, sb, xy)
        _, held, width = saddle_fit_with_width(img, sb, xy, blur, RADIUS_FRACTION)
        fitted = float(np.median(width[held]))
        assert abs(fitted - 2.5) < 0.2 and blur < 0.85 * 2.5, (fitted, blur)


@pytest.fixture(scope="module")
def tilted_25px() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The 25 px squares under blur 2.5 px without noise where the 1.2-spacing disc lost ground (the bench's seed
    1, its second pose; noise-free, so rendered alone): both images, (image, exact corners, the sector detector's
    corners in the same order, the board)."""
    size = (800, 600)
    board, rig = board_for_square_px(25, size), default_rig(size)
    rng = np.random.default_rng(1)
    pose = sample_board_poses(board, rig, 2, 25.0, rng)[1]
    view = render_board_view(board, rig, *pose, Optics(2.5, 0.0, 0.25), rng)
    out = []
    for img, truth in ((view.left, view.corners_left), (view.right, view.corners_right)):
        ok, sb = cv2.findChessboardCornersSB(img, board.inner_size, flags=_SB_FLAGS)
        assert ok
        out.append((img, truth, _in_truth_order(sb, truth), board))
    return out


def test_wide_disc_capped_at_six_edge_widths_on_25px_squares(tilted_25px) -> None:
    """On 25 px squares the wide disc is capped at WIDE_DISC_MAX_WIDTHS fitted edge widths: from the same start its
    corners err less than the 1.2-spacing disc's (18-24 px, whose model of straight neighbouring edges no longer
    holds: measured 0.009-0.010 against 0.014-0.017 px), and detect_board's corners err less than 0.8x the
    uncapped disc's on every image."""
    for img, truth, sb, board in tilted_25px:
        xy = board.object_points()[:, :2].astype(np.float64)
        grid = np.rint(xy / board.square_m)
        usual, held, width = saddle_fit_with_width(img, sb, grid, edge_blur_px(img, sb, grid), RADIUS_FRACTION)
        edge = float(np.median(width[held]))
        start = board_fit(usual, grid, (800, 600))[0]
        uncapped, _ = saddle_fit(img, start, grid, edge, WIDE_RADIUS_FRACTION)
        capped, ok = saddle_fit(img, start, grid, edge, WIDE_RADIUS_FRACTION,
                                max_radius_px=WIDE_DISC_MAX_WIDTHS * edge)
        err = lambda c: float(np.linalg.norm(np.asarray(c, np.float64) - truth, axis=1).mean())  # noqa: E731
        assert ok.all() and err(capped) < err(uncapped), (err(capped), err(uncapped))
        det = detect_board(img, board)
        assert det is not None and det.refinement["method"] == "saddle_fit_wide"
        assert err(_in_truth_order(det.corners, truth)) < 0.8 * err(uncapped)
