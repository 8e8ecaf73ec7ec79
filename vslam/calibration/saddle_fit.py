"""Chessboard corners by fitting a blurred-saddle intensity model to the pixels around each corner.

cornerSubPix only asks that the image gradient be orthogonal to the ray from the corner; on sharp edges the
gradient of box-sampled pixels aliases (a corner error that depends on where the corner falls inside its pixel) and
noise enters through every gradient. This fit models the intensities themselves: two edge lines through the corner
(c), each with an angle and a small curvature (lens distortion bows them), a Gaussian edge width sigma (defocus plus
the pixel's own box), the two grey levels (a +- b) and a linear shading gradient (vignetting):

    I(p) = a + b f1(d1) f2(d2) + g . (p - c) / r,    d_k = n_k . (p - c) + kappa_k (t_k . (p - c))^2,
    f_k(d) = erf(d / (sqrt2 sigma)) - erf((d - s_k+) / (sqrt2 sigma)) - erf((d + s_k-) / (sqrt2 sigma))

(n_k the line's unit normal, t_k its direction; f_k the blurred +-1 profile across the edge, with the neighbouring
parallel edges s_k+ / s_k- px away, taken from the grid neighbours and held fixed, so a blur wide against the
square does not pull c), fitted by damped Gauss-Newton on a disc of radius r about the starting corner, all corners
of a view at once. The model is the blurred checker exactly for perpendicular straight edges; for oblique ones it
keeps the checker's point symmetry about c, so the mismatch does not move c. Pixel centres are at integer
coordinates (OpenCV's convention, as cornerSubPix and the detectors).

Against the exact corners of boards_render (scripts/bench_calibration.py): on 50-90 px squares with noise 4 the
mean corner error is 0.010-0.024 px where cornerSubPix's best window and the sector detector give 0.05-0.07, and
the error is scatter (corner_refinement.fit_absorbed_excess 1.0-1.15), not the sector detector's smooth bias
(1.4-2), so fx and the baseline follow the smaller error.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erf

# Disc radius as a fraction of the corner's smallest distance to a grid neighbour: the disc must not reach the
# neighbouring corners' other edges.
RADIUS_FRACTION = 0.45
MAX_RADIUS_PX = 24
MIN_RADIUS_PX = 3
_ITERATIONS = 20
_N_PARAMS = 11  # cx cy phi1 phi2 kappa1 kappa2 log_sigma a b gx gy
# The edge width stays within 0.1-20 px (a fit that runs off to a vanishing or huge sigma fails the corner).
_LOG_SIGMA_MIN, _LOG_SIGMA_MAX = np.log(0.1), np.log(20.0)


def _neighbour_directions(corners: np.ndarray, board_xy: np.ndarray) -> tuple[list, np.ndarray]:
    """Per board axis (direction (N, 2) px from the corner's grid neighbours along it, zero when it has none; the
    index (N,) of the next neighbour along it and of the previous one, -1 when none), and each corner's smallest
    pixel distance (N,) to a grid neighbour (inf when it has none)."""
    xy = np.asarray(board_xy, np.float64)
    c = np.asarray(corners, np.float64)
    gaps = np.concatenate([np.diff(np.unique(xy[:, k])) for k in (0, 1)])
    step = float(gaps[gaps > 1e-9 * max(1.0, float(np.abs(xy).max()))].min())
    ij = np.rint((xy - xy.min(axis=0)) / step).astype(np.int64)
    grid = -np.ones(tuple(ij.max(axis=0) + 3), np.int64)  # padded by one on each side
    grid[ij[:, 0] + 1, ij[:, 1] + 1] = np.arange(len(c))
    nearest = np.full(len(c), np.inf)
    dirs = []
    for axis in (0, 1):
        off = np.eye(2, dtype=np.int64)[axis]
        fwd = grid[ij[:, 0] + 1 + off[0], ij[:, 1] + 1 + off[1]]
        back = grid[ij[:, 0] + 1 - off[0], ij[:, 1] + 1 - off[1]]
        vec = np.zeros_like(c)
        for nb, sgn in ((fwd, 1.0), (back, -1.0)):
            has = nb >= 0
            dv = c[nb[has]] - c[has]
            vec[has] += sgn * dv
            nearest[has] = np.minimum(nearest[has], np.linalg.norm(dv, axis=1))
        dirs.append((vec, fwd, back))
    return dirs, nearest


def _square_wave(d: np.ndarray, sig: np.ndarray, plus: np.ndarray, minus: np.ndarray,
                 reach: np.ndarray) -> tuple[np.ndarray, ...]:
    """The blurred +-1 profile across a corner's edge with the neighbouring parallel edges `plus` px ahead and
    `minus` px behind (along the normal): value, derivative in d, derivative in log sigma. The neighbouring edges
    are left out when no pixel (up to `reach` px from the corner) comes within 6 sigma of them."""
    k = 1 / (np.sqrt(2) * sig)
    gn = np.sqrt(2 / np.pi) / sig
    f = erf(d * k)
    g0 = gn * np.exp(-0.5 * (d / sig) ** 2)
    dg = d * g0
    if np.any(np.minimum(plus, minus) < reach + 6 * sig):
        f = f - erf((d - plus) * k) - erf((d + minus) * k)
        gp, gm = (gn * np.exp(-0.5 * (x / sig) ** 2) for x in (d - plus, d + minus))
        g0 = g0 - gp - gm
        dg = dg - (d - plus) * gp - (d + minus) * gm
    return f, g0, -dg


def _model(theta: np.ndarray, q0: np.ndarray, r: np.ndarray, spacing: np.ndarray,
           jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Model intensities (N, M) at pixel offsets q0 (N, M, 2) from the starting corners, and the Jacobian
    (N, M, 11) when `jac`; theta (N, 11) with the corner as an offset from the starting corner; spacing (N, 4) the
    distances px to the neighbouring edges (line 1 ahead, behind; line 2 ahead, behind)."""
    cx, cy, p1, p2, k1, k2, ls, a, b, gx, gy = (theta[:, i:i + 1] for i in range(_N_PARAMS))
    qx, qy = q0[..., 0] - cx, q0[..., 1] - cy
    sig = np.exp(np.clip(ls, _LOG_SIGMA_MIN, _LOG_SIGMA_MAX))
    out = []
    for phi, kap, sp, sm in ((p1, k1, spacing[:, 0:1], spacing[:, 1:2]), (p2, k2, spacing[:, 2:3], spacing[:, 3:4])):
        nx, ny = np.cos(phi), np.sin(phi)
        s = -ny * qx + nx * qy  # along the line, t = (-sin, cos)
        u = nx * qx + ny * qy
        d = u + kap * s**2
        e, g, h = _square_wave(d, sig, sp, sm, r[:, None] + 2.0)
        out.append((nx, ny, s, u, e, g, h))
    (n1x, n1y, s1, u1, e1, g1, h1), (n2x, n2y, s2, u2, e2, g2, h2) = out
    rr = r[:, None]
    pred = a + b * e1 * e2 + (gx * qx + gy * qy) / rr
    if not jac:
        return pred, None
    J = np.empty(pred.shape + (_N_PARAMS,))
    be2g1, be1g2 = b * e2 * g1, b * e1 * g2
    # d d_k / d c = -n_k - 2 kappa_k s_k t_k, t_k = (-n_ky, n_kx)
    J[..., 0] = be2g1 * (-n1x + 2 * k1 * s1 * n1y) + be1g2 * (-n2x + 2 * k2 * s2 * n2y) - gx / rr
    J[..., 1] = be2g1 * (-n1y - 2 * k1 * s1 * n1x) + be1g2 * (-n2y - 2 * k2 * s2 * n2x) - gy / rr
    # d d_k / d phi_k = s_k - 2 kappa_k s_k u_k
    J[..., 2] = be2g1 * (s1 - 2 * k1 * s1 * u1)
    J[..., 3] = be1g2 * (s2 - 2 * k2 * s2 * u2)
    J[..., 4] = be2g1 * s1**2
    J[..., 5] = be1g2 * s2**2
    J[..., 6] = b * (e2 * h1 + e1 * h2)
    J[..., 7] = 1.0
    J[..., 8] = e1 * e2
    J[..., 9] = qx / rr
    J[..., 10] = qy / rr
    return pred, J


def _saddle_fit(grey: np.ndarray, corners: np.ndarray, board_xy: np.ndarray, sigma0_px: float = 1.0,
               radius_fraction: float = RADIUS_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """saddle_fit without the floating-point warnings guard."""
    img = np.asarray(grey, np.float64)
    h, w = img.shape
    c0 = np.asarray(corners, np.float64).reshape(-1, 2)
    n = len(c0)
    ((ax0, f0, b0), (ax1, f1, b1)), nearest = _neighbour_directions(c0, board_xy)
    r = np.clip(radius_fraction * np.where(np.isfinite(nearest), nearest, 2 * MIN_RADIUS_PX), MIN_RADIUS_PX,
                MAX_RADIUS_PX)
    R = int(np.ceil(r.max()))
    oy, ox = np.mgrid[-R:R + 1, -R:R + 1]
    disc = ox**2 + oy**2 <= (R + 1) ** 2  # the largest disc about the rounded start holds every corner's
    base = np.rint(c0).astype(np.int64)
    px = base[:, None, 0] + ox[disc][None]
    py = base[:, None, 1] + oy[disc][None]
    inside = (px >= 0) & (py >= 0) & (px < w) & (py < h)
    q0 = np.stack([px - c0[:, None, 0], py - c0[:, None, 1]], axis=-1)
    wgt = (inside & (np.hypot(q0[..., 0], q0[..., 1]) <= r[:, None])).astype(np.float64)
    obs = img[np.clip(py, 0, h - 1), np.clip(px, 0, w - 1)]

    theta = np.zeros((n, _N_PARAMS))
    # Edge normals from the board axes: line 1 runs along axis 0, so its normal is axis 0 turned by 90 degrees.
    # A corner with neighbours along one axis only takes the other as perpendicular to it (the fit turns it).
    none0, none1 = ~ax0.any(axis=1), ~ax1.any(axis=1)
    ax0 = np.where(none0[:, None], np.column_stack([ax1[:, 1], -ax1[:, 0]]), ax0)
    ax1 = np.where(none1[:, None], np.column_stack([-ax0[:, 1], ax0[:, 0]]), ax1)
    for k, axis in ((2, ax0), (3, ax1)):
        theta[:, k] = np.arctan2(axis[:, 0], -axis[:, 1])
    # The neighbouring edges parallel to line 1 (it runs along axis 0) pass through the axis-1 neighbours, and
    # vice versa: their distances along each line's normal, far away (no edge) where the board ends.
    spacing = np.full((n, 4), 1e6)
    for k, (fwd, back) in enumerate(((f1, b1), (f0, b0))):
        normal = np.column_stack([np.cos(theta[:, 2 + k]), np.sin(theta[:, 2 + k])])
        for nb in (fwd, back):
            has = nb >= 0
            t = ((c0[nb[has]] - c0[has]) * normal[has]).sum(axis=1)
            rows = np.nonzero(has)[0]
            ahead = t > 0
            spacing[rows[ahead], 2 * k] = t[ahead]
            spacing[rows[~ahead], 2 * k + 1] = -t[~ahead]
    theta[:, 6] = np.log(max(float(sigma0_px), 0.5))
    # The grey levels and shading are linear given the geometry: start them by weighted least squares.
    _, J = _model(theta, q0, r, spacing, True)
    lin = [7, 8, 9, 10]
    A = J[..., lin] * wgt[..., None]
    theta[:, lin] = np.linalg.solve(np.einsum("nmi,nmj->nij", A, J[..., lin]) + 1e-9 * np.eye(4),
                                    np.einsum("nmi,nm->ni", A, obs)[..., None])[..., 0]
    lam = np.full(n, 1e-3)
    active = np.ones(n, bool)
    prev_theta, prev_cost = theta.copy(), np.full(n, np.inf)
    for _ in range(_ITERATIONS):
        a = np.nonzero(active)[0]
        if len(a) == 0:
            break
        pred, J = _model(theta[a], q0[a], r[a], spacing[a], True)
        res = obs[a] - pred
        cost = (wgt[a] * res**2).sum(axis=1)
        # A step that raised the cost is undone and retried with more damping (one model evaluation a step).
        worse = cost > prev_cost[a]
        if worse.any():
            wa = a[worse]
            theta[wa] = prev_theta[wa]
            lam[wa] *= 10
            pred_w, J_w = _model(theta[wa], q0[wa], r[wa], spacing[wa], True)
            pred[worse], J[worse] = pred_w, J_w
            res[worse] = obs[wa] - pred_w
            cost[worse] = prev_cost[wa]
        lam[a[~worse]] *= 0.3
        JW = J * wgt[a][..., None]
        H = np.matmul(JW.transpose(0, 2, 1), J)
        g = np.matmul(JW.transpose(0, 2, 1), res[..., None])[..., 0]
        diag = np.einsum("nii->ni", H)
        step = np.linalg.solve(H + (lam[a, None] * (diag + 1e-9))[..., None] * np.eye(_N_PARAMS),
                               g[..., None])[..., 0]
        prev_theta[a], prev_cost[a] = theta[a], cost
        theta[a] = theta[a] + step
        done = np.abs(step[:, :2]).max(axis=1) < 1e-4
        active[a[done]] = False
    # The last step of a corner that stopped is only small; take the better of it and the one before.
    pred, _ = _model(theta, q0, r, spacing, False)
    final = (wgt * (obs - pred) ** 2).sum(axis=1)
    back = final > prev_cost
    theta[back] = prev_theta[back]
    shift = theta[:, :2]
    # Held: moved less than 1.5 px, had a board axis to start from, and saw most of its disc inside the image.
    ok = ((np.hypot(shift[:, 0], shift[:, 1]) < 1.5) & ~(none0 & none1) & (wgt.sum(axis=1) > 0.8 * np.pi * r**2)
          & np.isfinite(shift).all(axis=1))
    out = c0.copy()
    out[ok] += shift[ok]
    return out, ok


def saddle_fit(grey: np.ndarray, corners: np.ndarray, board_xy: np.ndarray, sigma0_px: float = 1.0,
               radius_fraction: float = RADIUS_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """Corners (N, 2) float64 px refined by the blurred-saddle model fit, and per corner whether the fit held
    (N,) bool (False: kept at the start, e.g. a disc off the image or a fit that walked > 1.5 px away).

    `corners` (N, 2) px start the fit (within ~1 px), `board_xy` (N, 2) their board coordinates (any unit) give
    each corner's grid neighbours, `sigma0_px` the starting edge width (edge_blur_px's measure),
    `radius_fraction` the disc radius per px of the corner's smallest neighbour distance (smaller on a ChArUco
    board, whose markers come close to the corners).
    """
    # A diverging corner's exponentials over- or underflow on the way to being flagged: not worth a warning.
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        return _saddle_fit(grey, corners, board_xy, sigma0_px, radius_fraction)
