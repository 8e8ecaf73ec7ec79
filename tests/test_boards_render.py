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


# ---------------------------------------------------------------- per-view corner refinement against the truth

def _errors(corners: np.ndarray, truth: np.ndarray) -> float:
    """Mean corner error (px) allowing the chessboard's reversed listing."""
    c = np.asarray(corners, np.float64)
    return min(np.linalg.norm(c - truth, axis=1).mean(), np.linalg.norm(c[::-1] - truth, axis=1).mean())


@pytest.mark.parametrize("square_px, blur", [(12, 2.5), (50, 2.5), (25, 0.0)])
def test_chosen_refinement_beats_opencv_fixed_choices(square_px: float, blur: float) -> None:
    """vslam's per-view choice is at least as accurate (mean over views, against the exact truth) as the best of
    cornerSubPix 5x5, 11x11 and findChessboardCornersSB, on small blurred, large blurred and sharp boards."""
    from vslam.calibration.boards import find_chessboard
    from vslam.calibration.corner_refinement import subpix
    from vslam.simulation.boards_render import image_size_for_square_px

    size = image_size_for_square_px(square_px)
    rig = default_rig(size)
    board = board_for_square_px(square_px, size)
    views = render_board_set(board, rig, 3, square_px, Optics(blur, 3.0, 0.25), seed=0)
    errs: dict[str, list[float]] = {"vslam": [], "sp5": [], "sp11": [], "sb": []}
    for v in views:
        img, truth = v.left, v.corners_left
        info: dict = {}
        mine = find_chessboard(img, board.inner_size, info=info)
        if mine is None:  # neither detector finds some very small blurred boards
            continue
        assert info["fit_rms_px"] < 0.3
        errs["vslam"].append(_errors(mine, truth))
        ok, quad = cv2.findChessboardCorners(img, board.inner_size,
                                             flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        for name, half in (("sp5", 5), ("sp11", 11)):
            errs[name].append(_errors(subpix(img, quad.reshape(-1, 2), half), truth) if ok else np.inf)
        ok, sb = cv2.findChessboardCornersSB(img, board.inner_size, flags=cv2.CALIB_CB_EXHAUSTIVE
                                             | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
        errs["sb"].append(_errors(sb.reshape(-1, 2), truth) if ok else np.inf)
    assert len(errs["vslam"]) >= 2
    mean = {k: float(np.mean(v)) for k, v in errs.items()}
    assert mean["vslam"] <= min(mean["sp5"], mean["sp11"], mean["sb"]) * 1.05, mean
    assert mean["vslam"] < 0.12


def test_view_checks_against_rendered_truth() -> None:
    """Tilt from the calibrated camera equals the rendered board's tilt; coverage and bad-refinement flags react."""
    from vslam.calibration.boards import Detection, detect_board
    from vslam.calibration.view_checks import badly_refined, image_coverage, view_tilts_deg, view_warnings

    rig = default_rig()
    board = board_for_square_px(35, rig.image_size)
    views = render_board_set(board, rig, 3, 35, Optics(0.8, 2.0), seed=4)
    dets = [detect_board(v.left, board) for v in views]
    tilts = view_tilts_deg(board, dets, rig.K_left, rig.D_left)
    for t, v in zip(tilts, views):
        assert t == pytest.approx(np.degrees(np.arccos(abs(v.R_cb[2, 2]))), abs=0.5)
    cover = image_coverage(dets, rig.image_size)
    assert 0.1 < cover < 0.9
    full = Detection(np.array([[0, 0], [799, 0], [799, 599], [0, 599]], np.float32), np.arange(4))
    assert image_coverage([full], rig.image_size) == pytest.approx(1.0)
    # A view whose corners are jittered by 0.5 px no longer fits a planar board: flagged.
    jittered = [Detection(d.corners, d.ids, dict(d.refinement)) for d in dets]
    rng = np.random.default_rng(0)
    noisy = jittered[1].corners + rng.normal(0, 0.5, jittered[1].corners.shape).astype(np.float32)
    from vslam.calibration.corner_refinement import board_fit_rms

    grid = np.mgrid[0:board.inner_size[0], 0:board.inner_size[1]].T.reshape(-1, 2)
    jittered[1].refinement["fit_rms_px"] = board_fit_rms(noisy, grid)
    assert badly_refined(["a", "b", "c"], jittered) == ["b"]
    assert badly_refined(["a", "b", "c"], dets) == []
    warn = view_warnings("left", 0.2, [5.0, 8.0, 20.0], ["b"])
    assert len(warn) == 3 and "20%" in warn[0] and "tilt" in warn[1] and "b" in warn[2]
