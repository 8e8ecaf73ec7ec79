"""Sub-pixel corner refinement chosen per view by how well the refined corners fit a planar board.

One cornerSubPix window does not suit every camera, focus and board size (a window tuned on one set pulls blurred
or small squares wrong on another), and no fixed rule from the square size alone holds. So each view is refined
several ways (cornerSubPix with half windows from 1.5x the measured edge width (at least 2 px) up to 0.8 of the
smallest corner spacing, the blurred-saddle model fit of saddle_fit.py started from the best window's corners, the
sector detector's corners, the ChArUco detector's own) and the candidate kept is the one whose corners fit the board
best: a homography from the board plane followed by radial distortion (k1, k2 about the image centre), fitted per
view and candidate; the residual that is left is the corners' own scatter (px, RMS per coordinate, dof-corrected).
Measured against exact truth on the synthetic grid of scripts/bench_calibration.py, this residual tracks each
cornerSubPix window's true error within ~30 %; the sector detector's corners come out smoother than they are
accurate (true error 1.4-2.2x its residual), so it is kept only when its residual is below the best window's by
SB_PENALTY. What a fit cannot see is measured by fit_absorbed_excess (needs the truth, so the benchmark's): on that
grid (5 draws) cornerSubPix corners leave 0.8-1.2x what uncorrelated scatter leaves in the fit (2-2.4x at blur 2.5
on 12-25 px squares), the sector detector's 1.3-6.2x, a bias smooth over the board that moves fx and the baseline.
Measured offline on the same candidates and not adopted (draws no worse than the best of OpenCV's three, corner /
fx / baseline): the sector detector decided once per set instead of per view 55 / 27 / 31 of 63 (per view: 55 / 26
/ 31); never kept 33 / 12 / 20 of 42 (36 / 14 / 20); the largest window within 10 % of the best fit 48 / 31 / 29 of
63. So the per-view rule stayed; what removed the smooth bias is the saddle fit (session 8): its error is scatter
(excess 1.0-1.15 on 50-90 px squares), 2-5x smaller than the best window's, and its fit residual tracks it, so it is
kept whenever its residual is no worse than the best window's. On small squares under heavy blur (the usual disc
narrower than WIDE_DISC_BELOW_BLURS edge widths) a wide-disc fit is one more candidate (session 9): there the
usual disc's corners scatter 0.2 px and the sector detector's, kept before, carry a smooth bias (excess 2.4-6)
that moved fx 0.28 % and the baseline 0.36 % at 12 px squares, blur 2.5, noise 4. Session 10: the wide disc is
at most WIDE_DISC_MAX_WIDTHS edge widths and replaces only the corners whose usual disc is narrower than that; the
edge width is the usual fit's own (median fitted sigma), since edge_blur_px reads 1.6-1.9 px for a true 2.5 on
12 px squares. Uncapped (1.2 spacings, up to 24 px) on tilted 25 px squares under blur 2.5 its corners erred 0.020 px
against the usual disc's 0.015 (exact truth, 5 draws), and kept on 43 of 79 views it moved fx 0.011 -> 0.024 %.
"""

from __future__ import annotations

import cv2
import numpy as np

from vslam.calibration.saddle_fit import RADIUS_FRACTION, WIDE_RADIUS_FRACTION, saddle_fit, saddle_fit_with_width

_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
HALF_WINDOWS = (2, 3, 4, 5, 7, 9, 11, 15, 20)
# Largest half window as a fraction of the smallest corner spacing (a window reaching past the neighbouring
# corners of a tilted board is pulled by them).
MAX_WINDOW_FRACTION = 0.8
# Smallest half window per px of measured edge width (edge_blur_px).
MIN_WINDOW_PER_BLUR = 1.5
# The sector detector's corners are kept only when their fit residual times this is below the best window's.
SB_PENALTY = 1.6
# The saddle fit's disc on a ChArUco board, per px of corner spacing: inside the (1 - marker/square) / 2 gap.
SADDLE_CHARUCO_RADIUS_FRACTION = 0.12
# The wide-disc saddle fit is tried on a view whose usual disc (RADIUS_FRACTION of the smallest corner spacing)
# is narrower than this many measured edge widths: there the usual disc sees too little of the blurred saddle.
WIDE_DISC_BELOW_BLURS = 3.0
# The wide disc's radius is at most this many edge widths (the usual fit's fitted sigma): a disc of 1.2 spacings
# on 25 px squares under blur 2.5 reaches 18-24 px (7-10 edge widths), where the model's straight neighbouring
# edges held from the start no longer match the image, and its corners erred 0.020 px against the usual disc's
# 0.015; capped at 6 widths 0.011 (12 px squares: the cap is above 1.2 spacings, unchanged).
WIDE_DISC_MAX_WIDTHS = 6.0
# A view whose chosen corners scatter more than this about the board fit is reported as badly refined.
BAD_FIT_PX = 0.3


def _radial_fit_residuals(params: np.ndarray, board_xy: np.ndarray, px: np.ndarray, centre: np.ndarray,
                          scale: float) -> np.ndarray:
    """Residuals (2N,) px of pixels against a homography of the board followed by radial distortion k1, k2 about
    `centre` (radius in units of `scale` px); params = 8 homography entries (h33 = 1), k1, k2."""
    H = np.append(params[:8], 1.0).reshape(3, 3)
    q = np.column_stack([board_xy, np.ones(len(board_xy))]) @ H.T
    q = q[:, :2] / q[:, 2:3]
    d = (q - centre) / scale
    r2 = (d**2).sum(axis=1, keepdims=True)
    pred = centre + (q - centre) * (1 + params[8] * r2 + params[9] * r2**2)
    return (px - pred).ravel()


def board_fit(corners: np.ndarray, board_xy: np.ndarray,
              image_size: tuple[int, int] | None = None) -> tuple[np.ndarray, float] | None:
    """The best planar-board model of pixel corners (N, 2): a homography of the board points (N, 2, metres or
    squares) followed by radial distortion k1, k2 about the image centre (`image_size` (w, h); default: the
    corners' centre), fitted by least squares. Returns (the model's pixels (N, 2), RMS px per coordinate
    dof-corrected), or None for < 8 corners or a degenerate homography."""
    from scipy.optimize import least_squares

    n = len(corners)
    if n < 8:
        return None
    px = np.asarray(corners, np.float64).reshape(-1, 2)
    xy = np.asarray(board_xy, np.float64).reshape(-1, 2)
    # Board coordinates scaled to about unit size keep the homography's entries comparable.
    xy = (xy - xy.mean(axis=0)) / max(float(xy.std()), 1e-12)
    H, _ = cv2.findHomography(xy, px, 0)
    if H is None or abs(H[2, 2]) < 1e-12:
        return None
    H = H / H[2, 2]
    if image_size is None:
        centre = px.mean(axis=0)
        scale = float(np.linalg.norm(px.max(axis=0) - px.min(axis=0))) / 2
    else:
        centre = (np.asarray(image_size, np.float64) - 1) / 2
        scale = float(np.linalg.norm(image_size)) / 2
    x0 = np.concatenate([H.ravel()[:8], [0.0, 0.0]])
    sol = least_squares(_radial_fit_residuals, x0, args=(xy, px, centre, scale), method="lm", x_scale="jac")
    dof = 2 * n - 10
    return px - sol.fun.reshape(-1, 2), float(np.sqrt((sol.fun**2).sum() / max(dof, 1)))


def board_fit_rms(corners: np.ndarray, board_xy: np.ndarray, image_size: tuple[int, int] | None = None) -> float:
    """RMS (px, per coordinate, dof-corrected) of pixel corners (N, 2) about board_fit's model; inf when it has
    none (< 8 corners, degenerate homography)."""
    fit = board_fit(corners, board_xy, image_size)
    return float("inf") if fit is None else fit[1]


def fit_absorbed_excess(corners: np.ndarray, truth: np.ndarray, board_xy: np.ndarray,
                        image_size: tuple[int, int]) -> float:
    """How much of a view's corner error (corners - truth, (N, 2) px) the board fit cannot see, against scatter:
    the RMS of the error's smooth part (board_fit of the corners minus board_fit of the truth) over the RMS that
    uncorrelated errors of the same size leave in the fit's 10 parameters (sqrt(10 / 2N) x error RMS). About 1
    for scatter; above 1 for a bias that varies smoothly over the board (it calibrates wrong, the fit hides it).
    nan when either has no fit."""
    a, b = board_fit(corners, board_xy, image_size), board_fit(truth, board_xy, image_size)
    err = np.asarray(corners, np.float64) - np.asarray(truth, np.float64)
    rms = float(np.sqrt(np.mean(err**2)))
    if a is None or b is None or rms == 0:
        return float("nan")
    smooth = float(np.sqrt(np.mean((a[0] - b[0]) ** 2)))
    return smooth / (np.sqrt(10 / (2 * len(err))) * rms)


def _neighbour_pairs(board_xy: np.ndarray) -> np.ndarray:
    """Index pairs (M, 2), i < j, of corners that are grid neighbours on the board (one square apart)."""
    xy = np.asarray(board_xy, np.float64)
    d_board = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    step = np.min(d_board[d_board > 0])
    return np.argwhere(np.triu(np.abs(d_board - step) < 1e-6 * step, 1))


def corner_spacings(corners: np.ndarray, board_xy: np.ndarray) -> np.ndarray:
    """Each corner's smallest pixel distance (N,) px to a grid neighbour on the board (inf when it has none)."""
    ij = _neighbour_pairs(board_xy)
    c = np.asarray(corners, np.float64)
    d = np.linalg.norm(c[ij[:, 0]] - c[ij[:, 1]], axis=1)
    out = np.full(len(c), np.inf)
    np.minimum.at(out, ij[:, 0], d)
    np.minimum.at(out, ij[:, 1], d)
    return out


def smallest_spacing(corners: np.ndarray, board_xy: np.ndarray) -> float:
    """Smallest pixel distance (px) between corners that are grid neighbours on the board."""
    ij = _neighbour_pairs(board_xy)
    c = np.asarray(corners, np.float64)
    return float(np.linalg.norm(c[ij[:, 0]] - c[ij[:, 1]], axis=1).min())


def edge_blur_px(grey: np.ndarray, corners: np.ndarray, board_xy: np.ndarray, max_edges: int = 200) -> float:
    """Median edge width (px) of a view as a Gaussian sigma: across the square edge between neighbouring corners,
    contrast / (sqrt(2 pi) max gradient) of the grey profile at the edge's middle (a sharp edge reads ~0.5)."""
    ij = _neighbour_pairs(board_xy)[:max_edges]
    c = np.asarray(corners, np.float64)
    a, b = c[ij[:, 0]], c[ij[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    mid = 0.5 * (a + b)
    normal = np.column_stack([-(b - a)[:, 1], (b - a)[:, 0]]) / length[:, None]
    half = np.maximum(2.0, 0.35 * length)  # the profile stays inside the two squares the edge separates
    t = np.linspace(-1.0, 1.0, 41)
    pts = mid[:, None, :] + (half[:, None] * t[None, :])[..., None] * normal[:, None, :]
    prof = cv2.remap(grey.astype(np.float32), pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    step_px = half * (t[1] - t[0])
    contrast = np.abs(prof[:, -6:].mean(axis=1) - prof[:, :6].mean(axis=1))
    grad = np.abs(np.diff(prof, axis=1)).max(axis=1) / step_px
    ok = (contrast > 10) & (grad > 0)
    if not ok.any():
        return float("nan")
    return float(np.median(contrast[ok] / (np.sqrt(2 * np.pi) * grad[ok])))


def subpix(grey: np.ndarray, corners: np.ndarray, half: int) -> np.ndarray:
    """cv2.cornerSubPix with a (2 half + 1)^2 window on (N, 2) corners; (N, 2) float32."""
    c = np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2).copy()
    return cv2.cornerSubPix(grey, c, (half, half), (-1, -1), _CRITERIA).reshape(-1, 2)


def choose_refinement(grey: np.ndarray, initial: np.ndarray, board_xy: np.ndarray,
                      others: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, dict]:
    """The best-fitting refinement of one view's corners: (N, 2) float32 and a record of the choice.

    `initial` (N, 2) are the detector's corners, `board_xy` (N, 2) their board coordinates, `others` further
    candidates with the same corner order ('sb': the sector detector's, 'charuco': the ChArUco detector's).
    The record: method, half_window_px (None when not cornerSubPix), fit_rms_px, square_px (smallest spacing),
    edge_blur_px (the measured edge width, for the report), and every candidate's fit residual.
    """
    spacing = smallest_spacing(initial, board_xy)
    blur = edge_blur_px(grey, initial, board_xy)
    limit = max(2, int(MAX_WINDOW_FRACTION * spacing))
    # A window narrower than the blurred edge barely moves the corners from where they started, so its fit only
    # repeats the starting corners' (the sector detector's, too smooth to judge by their fit).
    low = MIN_WINDOW_PER_BLUR * blur if np.isfinite(blur) else 0.0
    sizes = [w for w in HALF_WINDOWS if low <= w <= limit] or [max(w for w in HALF_WINDOWS if w <= limit)]
    cands: dict[str, np.ndarray] = {f"w{w}": subpix(grey, initial, w) for w in sizes}
    size = (grey.shape[1], grey.shape[0])
    fits = {k: board_fit_rms(c, board_xy, size) for k, c in cands.items()}
    for k, c in (others or {}).items():
        fits[k] = board_fit_rms(c, board_xy, size)
        cands[k] = np.asarray(c, np.float32).reshape(-1, 2)
    windows = [k for k in fits if k.startswith("w")]
    best = min(windows, key=fits.__getitem__)
    # The saddle model fit, started from the best window's corners (within ~0.1 px); on a ChArUco board its disc
    # stays inside the gap between the corner and the markers.
    frac = SADDLE_CHARUCO_RADIUS_FRACTION if "charuco" in fits else RADIUS_FRACTION
    saddle, held, widths = saddle_fit_with_width(grey, cands[best], board_xy, blur if np.isfinite(blur) else 1.0,
                                                 frac, board_ends="charuco" not in fits)
    # The fit's own edge width reads the blur (2.50-2.54 px for a true 2.5 on 12-50 px squares) where
    # edge_blur_px's short profiles read 1.6-2.2 on small squares.
    edge_px = float(np.median(widths[held])) if held.any() else blur
    cands["saddle"] = saddle.astype(np.float32)
    fits["saddle"] = board_fit_rms(saddle, board_xy, size)
    if fits["saddle"] <= fits[best]:
        best = "saddle"
    # Small squares under heavy blur: the usual disc sees too little of the saddle (its corners scatter 0.2 px at
    # 12 px squares and blur 2.5); a disc past the neighbouring corners, with the neighbouring squares and the
    # board's white surround modelled, sees enough (scripts/bench_calibration.py).
    # It starts from the board fit of the best corners so far: the neighbouring edges it holds come from its
    # start, and the board fit's are smooth where any candidate's own scatter 0.1-0.2 px there. The sector
    # detector's corners carry a bias smooth over the board there (fit_absorbed_excess 2.4-6 at 12 px squares,
    # blur 2.5; it moved fx 0.28 % and the baseline 0.36 %), which its small fit residual hides: against a
    # wide fit that held, they are not kept.
    wide_held = False
    # Its disc is at most WIDE_DISC_MAX_WIDTHS edge widths; corners whose usual disc is already that wide keep
    # the usual fit.
    n_wide = 0
    if "charuco" not in fits and np.isfinite(edge_px) and frac * spacing < WIDE_DISC_BELOW_BLURS * edge_px:
        start = board_fit(cands[best], board_xy, size)
        wide, ok = saddle_fit(grey, cands[best] if start is None else start[0], board_xy, edge_px,
                              WIDE_RADIUS_FRACTION, max_radius_px=WIDE_DISC_MAX_WIDTHS * edge_px)
        wider = frac * corner_spacings(initial, board_xy) < WIDE_DISC_MAX_WIDTHS * edge_px
        merged = cands[best].astype(np.float64)
        merged[wider] = wide[wider]
        n_wide = int(wider.sum())
        cands["saddle_wide"] = merged.astype(np.float32)
        fits["saddle_wide"] = board_fit_rms(merged, board_xy, size)
        wide_held = bool(ok[wider].all()) and fits["saddle_wide"] < BAD_FIT_PX
        if wide_held or fits["saddle_wide"] <= fits[best]:
            best = "saddle_wide"
    if "charuco" in fits and fits["charuco"] <= fits[best]:
        best = "charuco"
    if "sb" in fits and fits["sb"] * SB_PENALTY < fits[best] and not wide_held:
        best = "sb"
    info = {
        "method": "cornerSubPix" if best.startswith("w") else {"sb": "findChessboardCornersSB",
                                                                 "charuco": "CharucoDetector",
                                                                 "saddle": "saddle_fit",
                                                                 "saddle_wide": "saddle_fit_wide"}[best],
        "half_window_px": int(best[1:]) if best.startswith("w") else None,
        "fit_rms_px": round(fits[best], 4),
        "square_px": round(spacing, 2),
        "edge_blur_px": round(blur, 2),
        "edge_width_fit_px": round(edge_px, 2),
        "wide_disc_corners": n_wide if best == "saddle_wide" else 0,
        "candidates_fit_rms_px": {k: round(v, 4) for k, v in fits.items()},
    }
    return cands[best], info
