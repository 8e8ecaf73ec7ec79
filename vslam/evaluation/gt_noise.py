"""How noisy the ground truth itself is: the per-frame scatter of its positions about a smooth motion.

A trajectory estimate cannot be scored below the noise of the reference it is compared with: if the ground-truth
positions scatter by sigma about the true path, a perfect estimate still shows an APE RMSE of about that scatter.
The scatter is measured by fitting a low-degree polynomial in time to each frame's neighbours (a sliding window,
local polynomial regression) and taking the residual at the window's centre, corrected by the hat-matrix leverage
of the centre sample so that white noise of standard deviation sigma per axis reads sigma * sqrt(3) (the RMS of a
3-D error vector, comparable with APE RMSE).
"""

from __future__ import annotations

import numpy as np

from vslam.errors import VslamError


def centre_leverage(offsets: np.ndarray, degree: int) -> float | np.ndarray:
    """Hat-matrix diagonal (0..1) at offset 0 of a least-squares polynomial of `degree` fitted at `offsets` (s):
    offsets (W,) give a float, a stack (K, W) one value per window (K,)."""
    dt = np.asarray(offsets, np.float64)
    V = dt[..., None] ** np.arange(degree + 1)
    VtV = np.einsum("...wi,...wj->...ij", V, V)
    # h = e0^T (V^T V)^-1 e0: the centre's row of V is (1, 0, 0, ...).
    e0 = np.broadcast_to(np.eye(degree + 1)[:, :1], VtV.shape[:-1] + (1,))
    h = np.linalg.solve(VtV, e0)[..., 0, 0]
    return float(h) if dt.ndim == 1 else h


def ground_truth_scatter(times: np.ndarray, positions: np.ndarray, half_window: int = 7, degree: int = 2) -> float:
    """RMS (m) of the 3-D scatter of ground-truth positions (N, 3) at times (N,) s about local polynomials of
    `degree` over 2 * half_window + 1 frames, leverage-corrected: about the APE RMSE a perfect estimate would get."""
    t = np.asarray(times, np.float64)
    p = np.asarray(positions, np.float64)
    n, w = len(t), int(half_window)
    if p.shape != (n, 3):
        raise VslamError(f"ground-truth positions must be (N, 3) beside N times, got {p.shape} and {t.shape}")
    if n < 2 * w + 1 or w < degree:
        raise VslamError(f"ground truth too short to measure its scatter: {n} poses, need {2 * w + 1} "
                         f"(half window {w}, degree {degree})")
    # Every window at once: offsets (K, 2w+1) from each centre, Vandermonde rows (K, 2w+1, degree+1), and the
    # normal equations solved batched; the fit's value at offset 0 is its constant term.
    win = np.lib.stride_tricks.sliding_window_view(np.arange(n), 2 * w + 1)  # (K, 2w+1) frame indices
    dt = t[win] - t[w:n - w, None]
    V = dt[..., None] ** np.arange(degree + 1)
    VtV = np.einsum("kwi,kwj->kij", V, V)
    coef = np.linalg.solve(VtV, np.einsum("kwi,kwd->kid", V, p[win]))  # (K, degree+1, 3)
    r = p[w:n - w] - coef[:, 0, :]
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1) / (1.0 - centre_leverage(dt, degree)))))


def scatter_or_none(times: np.ndarray, positions: np.ndarray, half_window: int = 7) -> float | None:
    """ground_truth_scatter (m), or None where it cannot be measured (too few poses, times not increasing)."""
    t = np.asarray(times, np.float64)
    if len(t) < 2 * half_window + 1 or not np.all(np.diff(t) > 0):
        return None
    return ground_truth_scatter(t, positions, half_window)
