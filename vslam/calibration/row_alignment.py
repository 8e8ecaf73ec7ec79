"""How well the rows of a rectified stereo pair line up: the sub-pixel vertical offset of the right image at matched
points, and its fit over the image (offset, roll-like slope across u, zoom-like slope down v).

A rectified rig puts a point on the same row in both images; the stereo matcher searches only that row. Where the
right image is off by dv rows, the matcher compares the left patch with content dv rows away, and on surfaces whose
disparity changes down the image (the road: about b / h px per row) that turns into a disparity error of about
(b / h) dv that depends on where the point is. Measured on KITTI raw 0001 (-0.23 px mean, -0.04 px on the left third
of the image to -0.41 px on the right) and S2 (+0.49 to -0.34 px across the image); the renderer's pairs: 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vslam.errors import VslamError


@dataclass
class RowAlignment:
    """Fit dv = offset + slope_u (u - cx) + slope_v (v - cy) of the right image's row offsets (px, px/px), from
    n matches; dv > 0: the right image shows a left-image row dv px further down. Also the median offset (px)."""

    offset_px: float
    slope_u: float
    slope_v: float
    median_px: float
    n: int

    def at(self, u: np.ndarray, v: np.ndarray, cx: float, cy: float) -> np.ndarray:
        """The fitted row offset (px) at level-0 pixels (u, v) of an image with principal point (cx, cy)."""
        return self.offset_px + self.slope_u * (np.asarray(u) - cx) + self.slope_v * (np.asarray(v) - cy)


def row_offsets(
    left: np.ndarray, right: np.ndarray, u_left: np.ndarray, v: np.ndarray, u_right: np.ndarray,
    half_window: int = 5, row_search: int = 3, col_search: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel row offsets (N,) px of the right image at N stereo matches (left (u_left, v), right column u_right,
    level-0 px, in uint8 grey rectified images): zero-mean SAD of the (2w+1)^2 left patch over right patches at
    rows v + [-row_search, row_search] and columns u_right + [-col_search, col_search], equiangular interpolation in
    the row at the best column; and a mask (N,) of the matches with an interior minimum and |dv| <= row_search - 0.5."""
    if left.shape != right.shape or left.ndim != 2:
        raise VslamError(f"row_offsets needs two grey images of one size, got {left.shape} and {right.shape}")
    h, w_img = left.shape
    w, R, C = half_window, row_search, col_search
    ul, vv, ur = (np.rint(np.asarray(x, np.float64)).astype(np.int64) for x in (u_left, v, u_right))
    inside = ((vv - w - R >= 0) & (vv + w + R < h) & (ul - w >= 0) & (ul + w < w_img)
              & (ur - w - C >= 0) & (ur + w + C < w_img))
    dv = np.full(len(ul), np.nan)
    ok = np.zeros(len(ul), bool)
    idx = np.flatnonzero(inside)
    if len(idx) == 0:
        return dv, ok
    k = np.arange(-w, w + 1)
    L = left.astype(np.float32)[(vv[idx, None, None] + k[None, :, None]), (ul[idx, None, None] + k[None, None, :])]
    L -= L.mean(axis=(1, 2), keepdims=True)
    rows, cols = np.arange(-R, R + 1), np.arange(-C, C + 1)
    cost = np.empty((len(idx), len(rows), len(cols)), np.float32)
    rf = right.astype(np.float32)
    for a, dr in enumerate(rows):
        for b, dc in enumerate(cols):
            P = rf[(vv[idx, None, None] + dr + k[None, :, None]), (ur[idx, None, None] + dc + k[None, None, :])]
            P -= P.mean(axis=(1, 2), keepdims=True)
            cost[:, a, b] = np.abs(L - P).sum(axis=(1, 2))
    flat = cost.reshape(len(idx), -1).argmin(axis=1)
    a, b = np.divmod(flat, len(cols))
    interior = (a > 0) & (a < len(rows) - 1) & (b > 0) & (b < len(cols) - 1)
    ac = np.clip(a, 1, len(rows) - 2)
    r = np.arange(len(idx))
    cm, c0, cp = cost[r, ac - 1, b], cost[r, ac, b], cost[r, ac + 1, b]
    # Equiangular (symmetric V) interpolation: an SAD cost is V-shaped about its minimum, where a parabola through
    # the three costs pulls the estimate towards the integer row (0.21 px read for a 0.30 px shift).
    den = 2.0 * (np.maximum(cm, cp) - c0)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(den > 0, (cm - cp) / den, np.nan)
    d = (ac - R) + frac
    good = interior & np.isfinite(d) & (np.abs(d) <= R - 0.5)
    dv[idx] = d
    ok[idx] = good
    return dv, ok


def fit_row_alignment(u: np.ndarray, v: np.ndarray, dv: np.ndarray, cx: float, cy: float,
                      rounds: int = 3) -> RowAlignment:
    """Least-squares fit dv = offset + slope_u (u - cx) + slope_v (v - cy) over row offsets dv (N,) px at level-0
    pixels (u, v), re-fitted `rounds` times without the residuals beyond 3 robust sigmas."""
    u, v, dv = (np.asarray(x, np.float64) for x in (u, v, dv))
    keep = np.isfinite(dv)
    if keep.sum() < 10:
        raise VslamError(f"fit_row_alignment: {int(keep.sum())} row offsets, need at least 10 matched points")
    A = np.column_stack([np.ones_like(u), u - cx, v - cy])
    coef = np.zeros(3)
    for _ in range(max(1, rounds)):
        coef = np.linalg.lstsq(A[keep], dv[keep], rcond=None)[0]
        res = dv - A @ coef
        mad = 1.4826 * np.median(np.abs(res[keep]))
        keep = np.isfinite(dv) & (np.abs(res) <= 3.0 * max(mad, 1e-3))
    return RowAlignment(float(coef[0]), float(coef[1]), float(coef[2]), float(np.median(dv[keep])), int(keep.sum()))


def shift_rows(image: np.ndarray, alignment: RowAlignment, cx: float, cy: float, undo: bool = False) -> np.ndarray:
    """`image` (grey) resampled (bicubic) so that its content at row v appears at row v + alignment.at(u, v), or,
    with `undo`, at row v - alignment.at(u, v) (what lines a right image up again with its left image)."""
    h, w = image.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    dv = alignment.at(xs, ys, cx, cy).astype(np.float32)
    map_y = ys + dv if undo else ys - dv
    return cv2.remap(image, xs, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def estimate_row_alignment(
    pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]], cx: float, cy: float,
    iterations: int = 3,
) -> RowAlignment:
    """Row alignment of a rig from stereo pairs [(left, right, u_left (N,), v (N,), u_right (N,))] (uint8 grey,
    level-0 px matches): row offsets fitted, the right images lined up by the fit, the residual offsets measured and
    added, `iterations` times; a sub-pixel SAD step reads a fraction of a pixel short (about 0.8 x), so each round
    leaves about a fifth of the last residual (on renders shifted by a known roll it settles a tenth short)."""
    total = RowAlignment(0.0, 0.0, 0.0, 0.0, 0)
    for _ in range(max(1, iterations)):
        u, v, dv = [], [], []
        for left, right, ul, vv, ur in pairs:
            aligned = right if total.n == 0 else shift_rows(right, total, cx, cy, undo=True)
            off, ok = row_offsets(left, aligned, ul, vv, ur)
            u.append(np.asarray(ul)[ok]), v.append(np.asarray(vv)[ok]), dv.append(off[ok])
        step = fit_row_alignment(np.concatenate(u), np.concatenate(v), np.concatenate(dv), cx, cy)
        total = RowAlignment(total.offset_px + step.offset_px, total.slope_u + step.slope_u,
                             total.slope_v + step.slope_v, total.median_px + step.median_px, step.n)
    return total
