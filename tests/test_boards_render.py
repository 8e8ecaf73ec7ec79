"""Synthetic calibration boards (vslam.simulation.boards_render): exact geometry against OpenCV and closed forms."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vslam.calibration.boards import Board, find_charuco
from vslam.simulation.boards_render import (
    Optics, RigTruth, board_for_square_px, default_rig, project_board, render_board_set, render_clean,
    undistort_normalized,
)


def test_undistortion_inverts_opencv_distortion() -> None:
    """Newton's inverse of the k1 k2 p1 p2 k3 model, re-distorted by cv2.projectPoints, gives the input back."""
    rng = np.random.default_rng(0)
    D = default_rig().D_left
    xd = rng.uniform(-0.6, 0.6, 500)
    yd = rng.uniform(-0.45, 0.45, 500)
    x, y = undistort_normalized(xd, yd, D)
    back, _ = cv2.projectPoints(np.column_stack([x, y, np.ones_like(x)]).reshape(-1, 1, 3), np.zeros(3),
                                np.zeros(3), np.eye(3), D)
    np.testing.assert_allclose(back.reshape(-1, 2), np.column_stack([xd, yd]), atol=1e-11)


def test_edge_pixel_is_its_area_coverage() -> None:
    """Fronto-parallel board, no distortion: a pixel cut by a square edge holds the covered area fraction (exact
    for an edge on the 8x8 sample lattice; in general to 1/16 px)."""
    board = Board(4, 3, 0.1)
    K = np.array([[500.0, 0, 100.0], [0, 500.0, 80.0], [0, 0, 1]])
    # Board x = 0 (a square edge) at u = 100.25: pixel 100 spans [99.5, 100.5], so 0.75 of it is left of the edge.
    z = 2.0
    t = np.array([0.25 / 500 * z, 0.05 * 0.5, z])  # a row inside the first square row, away from corners
    img = render_clean(board, K, np.zeros(5), (200, 160), np.eye(3), t)
    v = int(round(80 + 500 * (t[1] - 0.05) / z))  # centre of square row j = 0 (y in [-0.1, 0])
    left_grey, right_grey = img[v, 95], img[v, 105]
    assert {round(float(left_grey), 6), round(float(right_grey), 6)} == {0.1, 0.9}
    expected = 0.75 * left_grey + 0.25 * right_grey
    assert img[v, 100] == pytest.approx(expected, abs=1e-6)


def test_sharp_large_board_corners_match_truth() -> None:
    """findChessboardCornersSB on sharp renders (50 px squares, mildly tilted) agrees with the projected truth."""
    rig = default_rig()
    board = board_for_square_px(50, rig.image_size)
    views = render_board_set(board, rig, 2, 50, Optics(), seed=3, max_tilt_deg=20)
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
    for v in views:
        for img, truth in ((v.left, v.corners_left), (v.right, v.corners_right)):
            ok, c = cv2.findChessboardCornersSB(img, board.inner_size, flags=flags)
            assert ok
            c = c.reshape(-1, 2).astype(np.float64)
            err = min(np.linalg.norm(c - truth, axis=1).mean(), np.linalg.norm(c[::-1] - truth, axis=1).mean())
            assert err < 0.1


def test_truth_is_the_rigs_projection() -> None:
    """The right truth is the left board pose moved by x_r = R x_l + T and projected with the right K, D."""
    rig = default_rig()
    board = board_for_square_px(35, rig.image_size)
    v = render_board_set(board, rig, 1, 35, Optics(blur_px=1.0, noise_grey=2.0), seed=1)[0]
    p_left = board.object_points().astype(np.float64) @ v.R_cb.T + v.t_cb
    p_right = p_left @ rig.R.T + rig.T
    px, _ = cv2.projectPoints(p_right.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), rig.K_right, rig.D_right)
    np.testing.assert_allclose(v.corners_right, px.reshape(-1, 2), atol=1e-9)
    assert v.left.dtype == np.uint8 and v.left.shape == (rig.image_size[1], rig.image_size[0])


def test_charuco_render_is_detected_at_its_truth() -> None:
    """ChArUco renders: OpenCV's detector finds the corners with the right ids, near the truth."""
    rig = default_rig()
    board = board_for_square_px(50, rig.image_size, charuco=True)
    v = render_board_set(board, rig, 1, 50, Optics(blur_px=0.8), seed=2, max_tilt_deg=25)[0]
    det = find_charuco(v.left, board)
    assert det is not None and len(det) >= 0.9 * len(board.object_points())
    assert np.linalg.norm(det.corners - v.corners_left[det.ids], axis=1).mean() < 0.15


def test_board_does_not_fit_raises() -> None:
    """A board too large for the image cannot be placed: a clear error, not an endless loop."""
    from vslam.simulation.boards_render import sample_board_poses

    rig = RigTruth(*(getattr(default_rig((320, 240)), k) for k in ("K_left", "D_left", "K_right", "D_right", "R",
                                                                      "T")), (320, 240))
    with pytest.raises(RuntimeError, match="could place only"):
        sample_board_poses(Board(9, 6, 0.1), rig, 3, 90, np.random.default_rng(0), max_tries=200)
