"""The board fit behind the per-view corner refinement choice, and the measure of what it cannot see."""

from __future__ import annotations

import numpy as np

from vslam.calibration.corner_refinement import board_fit, board_fit_rms, fit_absorbed_excess

_SIZE = (640, 480)


def _board_view() -> tuple[np.ndarray, np.ndarray]:
    """A 9x6 board (square units) under a perspective homography: board points (54, 2), pixels (54, 2)."""
    xy = np.mgrid[0:9, 0:6].T.reshape(-1, 2).astype(np.float64)
    H = np.array([[30.0, 2.0, 100.0], [1.0, 28.0, 80.0], [1e-3, 2e-3, 1.0]])
    q = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    return xy, q[:, :2] / q[:, 2:]


def test_board_fit_reproduces_a_homography() -> None:
    xy, px = _board_view()
    model, rms = board_fit(px, xy, _SIZE)
    np.testing.assert_allclose(model, px, atol=1e-6)
    assert rms < 1e-6 and board_fit_rms(px, xy, _SIZE) == rms
    assert board_fit(px[:7], xy[:7], _SIZE) is None and board_fit_rms(px[:7], xy[:7], _SIZE) == float("inf")


def test_fit_absorbed_excess_is_one_for_scatter_and_large_for_a_smooth_bias() -> None:
    """Uncorrelated errors leave sqrt(10 / 2N) of their RMS in the fit's 10 parameters (the least-squares
    projection), so their excess averages 1; a 1 % scale bias under the same scatter is nearly all absorbed."""
    xy, px = _board_view()
    rng = np.random.default_rng(0)
    iid = [fit_absorbed_excess(px + rng.normal(0, 0.05, px.shape), px, xy, _SIZE) for _ in range(300)]
    assert abs(np.mean(iid) - 1.0) < 0.05
    scaled = px + 0.01 * (px - px.mean(axis=0))
    biased = [fit_absorbed_excess(scaled + rng.normal(0, 0.02, px.shape), px, xy, _SIZE) for _ in range(50)]
    assert np.median(biased) > 2.5
    # The same biased corners fit the board about as well as the truth plus scatter: the fit alone cannot tell.
    assert board_fit_rms(scaled + rng.normal(0, 0.02, px.shape), xy, _SIZE) < 0.03
