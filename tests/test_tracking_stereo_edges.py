"""Stereo sub-pixel matching at an occluding edge (stereo.edge_check_px), against exact truth: a textured
foreground at 12 px of disparity in front of a textured background at 4 px, rendered by exact shifts."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from vslam.tracking.stereo_matching import straddles_depth_edge, subpixel_right_column

EDGE, D_FG, D_BG = 200, 12.0, 4.0  # the foreground covers columns < EDGE of the left image


def _texture(seed: int, shape: tuple[int, int]) -> np.ndarray:
    """Band-limited random texture, grey levels 30-230."""
    t = gaussian_filter(np.random.default_rng(seed).normal(size=shape), 1.5)
    return 130.0 + 100.0 * t / np.abs(t).max()


def _pair() -> tuple[np.ndarray, np.ndarray]:
    """Left and right uint8 images (120 x 400): left column x shows the foreground below EDGE, the right image's
    column x the foreground where x + D_FG < EDGE, elsewhere the background at x + D_BG."""
    h, w = 120, 400
    fg, bg = _texture(1, (h, w + 40)), _texture(2, (h, w + 40))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    sample = lambda img, x: map_coordinates(img, [yy, x], order=3)  # noqa: E731
    left = np.where(xx < EDGE, sample(fg, xx), sample(bg, xx))
    right = np.where(xx + D_FG < EDGE, sample(fg, xx + D_FG), sample(bg, xx + D_BG))
    return np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)


def test_background_points_beside_an_occluding_edge_read_the_foreground_and_are_flagged():
    """Background points 1-3 px right of the edge: the 11 x 11 patch reads their disparity high (towards the
    foreground's 12 px, +0.08-0.12 px on average); the half-patch check flags most of them (> 50 %). Background
    points 5-40 px away read within 0.02 px and none is flagged."""
    left, right = _pair()
    v = np.arange(12, 108, 4).astype(np.float64)

    def measure(offsets: list[int]) -> tuple[np.ndarray, np.ndarray]:
        u = np.repeat(EDGE + np.array(offsets, np.float64), len(v))
        vv = np.tile(v, len(offsets))
        ur, ul0, ok = subpixel_right_column(left, right, u, vv, u - D_BG, 5, 4)
        flagged = straddles_depth_edge(left, right, np.rint(vv).astype(np.int64), np.rint(u).astype(np.int64),
                                       np.rint(u - D_BG).astype(np.int64), 5, 4, 0.5)
        return (ul0 - ur)[ok] - D_BG, flagged

    err, flagged = measure([1, 2, 3])
    assert np.mean(err) > 0.05, err
    assert flagged.mean() > 0.5, flagged
    err, flagged = measure([5, 8, 12, 20, 40])
    assert np.abs(np.mean(err)) < 0.02, err
    assert not flagged.any(), flagged
