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

The profiles f_k carry the next two square edges on each side (from the grid neighbours and theirs), and on a
chessboard the board's end: past the last corner one more square, then white paper, so I = a + b f1 f2 +
|b| (1 - X1 X2) with X_k the blurred extent of the board across line k (issue 14, session 9). That lets a disc
reach past the neighbouring corners (WIDE_RADIUS_FRACTION): at 12 px squares under blur 2.5 the usual disc
(~4 px) scatters 0.2 px even when started at the truth, a 1.2-spacing disc 0.03-0.05 px (border corners
0.22-0.35 px without the board's end, 0.02-0.06 with it). A wider disc is not better everywhere: the neighbouring
edges are straight and held where the start puts them, so on 25 px squares a 1.2-spacing disc (18-24 px) erred
more than the usual one; corner_refinement caps it at a few fitted edge widths (saddle_fit_with_width's sigma).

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
# The wide disc for small squares under heavy blur (corner_refinement): past the neighbouring corners, whose
# squares the model holds where the grid puts them, up to the board's white surround.
WIDE_RADIUS_FRACTION = 1.2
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


def _profile(d: np.ndarray, sig: np.ndarray, pos: np.ndarray, jump: np.ndarray, const: np.ndarray,
             reach: np.ndarray) -> tuple[np.ndarray, ...]:
    """A blurred piecewise-constant profile across a corner's edge: const + sum_j jump_j / 2 erf((d - pos_j) /
    (sqrt2 sigma)) at distances d (N, M) px along the normal, edges at pos (N, E) px with jumps (N, E); value,
    derivative in d, derivative in log sigma. An edge no pixel (up to `reach` (N,) px from the corner) comes
    within 6 sigma of is folded into the constant (its erf is +-1 there)."""
    k = 1 / (np.sqrt(2) * sig)
    gn = np.sqrt(2 / np.pi) / sig
    near = (np.abs(pos) < (reach + 6 * sig[:, 0])[:, None]) & (jump != 0)
    c = const + 0.5 * (jump * np.where(near, 0.0, -np.sign(pos))).sum(axis=1)
    f = np.broadcast_to(c[:, None], d.shape).copy()
    g = np.zeros(d.shape)
    dg = np.zeros(d.shape)
    for j in np.nonzero(near.any(axis=0))[0]:
        hj = np.where(near[:, j], 0.5 * jump[:, j], 0.0)[:, None]
        x = d - pos[:, j:j + 1]
        f += hj * erf(x * k)
        gj = hj * gn * np.exp(-0.5 * (x / sig) ** 2)
        g += gj
        dg += x * gj
    return f, g, -dg


def _model(theta: np.ndarray, q0: np.ndarray, r: np.ndarray, edges: tuple, jac: bool
           ) -> tuple[np.ndarray, np.ndarray | None]:
    """Model intensities (N, M) at pixel offsets q0 (N, M, 2) from the starting corners, and the Jacobian
    (N, M, 11) when `jac`; theta (N, 11) with the corner as an offset from the starting corner; `edges` per line
    the checker profile's (pos, jump, const) and the board's extent's (pos, jump, const) (_edge_layout's)."""
    cx, cy, p1, p2, k1, k2, ls, a, b, gx, gy = (theta[:, i:i + 1] for i in range(_N_PARAMS))
    qx, qy = q0[..., 0] - cx, q0[..., 1] - cy
    sig = np.exp(np.clip(ls, _LOG_SIGMA_MIN, _LOG_SIGMA_MAX))
    reach = r + 2.0
    out = []
    for phi, kap, (checker, extent) in ((p1, k1, edges[0]), (p2, k2, edges[1])):
        nx, ny = np.cos(phi), np.sin(phi)
        s = -ny * qx + nx * qy  # along the line, t = (-sin, cos)
        u = nx * qx + ny * qy
        d = u + kap * s**2
        out.append((nx, ny, s, u, _profile(d, sig, *checker, reach), _profile(d, sig, *extent, reach)))
    (n1x, n1y, s1, u1, (e1, g1, h1), (x1, xg1, xh1)), (n2x, n2y, s2, u2, (e2, g2, h2), (x2, xg2, xh2)) = out
    rr = r[:, None]
    # Inside the board the checker (a +- b); past its end the paper is white (a + |b|): I = a + b F1 F2 +
    # |b| (1 - X1 X2), X_k the blurred extent of the board (1 on it, 0 past its end) across line k.
    ab = np.abs(b)
    pred = a + b * e1 * e2 + ab * (1 - x1 * x2) + (gx * qx + gy * qy) / rr
    if not jac:
        return pred, None
    J = np.empty(pred.shape + (_N_PARAMS,))
    dd1 = b * e2 * g1 - ab * x2 * xg1  # d pred / d d_1
    dd2 = b * e1 * g2 - ab * x1 * xg2
    # d d_k / d c = -n_k - 2 kappa_k s_k t_k, t_k = (-n_ky, n_kx)
    J[..., 0] = dd1 * (-n1x + 2 * k1 * s1 * n1y) + dd2 * (-n2x + 2 * k2 * s2 * n2y) - gx / rr
    J[..., 1] = dd1 * (-n1y - 2 * k1 * s1 * n1x) + dd2 * (-n2y - 2 * k2 * s2 * n2x) - gy / rr
    # d d_k / d phi_k = s_k - 2 kappa_k s_k u_k
    J[..., 2] = dd1 * (s1 - 2 * k1 * s1 * u1)
    J[..., 3] = dd2 * (s2 - 2 * k2 * s2 * u2)
    J[..., 4] = dd1 * s1**2
    J[..., 5] = dd2 * s2**2
    J[..., 6] = b * (e2 * h1 + e1 * h2) - ab * (x2 * xh1 + x1 * xh2)
    J[..., 7] = 1.0
    J[..., 8] = e1 * e2 + np.sign(b) * (1 - x1 * x2)
    J[..., 9] = qx / rr
    J[..., 10] = qy / rr
    return pred, J


def _edge_layout(c0: np.ndarray, normal: np.ndarray, fwd: np.ndarray, back: np.ndarray,
                 board_ends: bool) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """The edges parallel to one of each corner's lines, from the corners c0 (N, 2) px, the line's unit normal
    (N, 2) and the grid neighbours (N,) ahead / behind along the board axis that crosses the line (-1: none):
    the checker profile's (pos (N, 5) px along the normal, jumps (N, 5), constant (N,)) and the board extent's
    (pos (N, 2), jumps (N, 2), constant (N,)), for _profile.

    Per side of the line, the next two square edges sit at the grid neighbour and at its own neighbour. Where
    the grid stops, the board has one more square (as wide as the last one times the ratio of the last two)
    and then ends in white paper (`board_ends`; a ChArUco board's missing corners are only unseen, so there the
    pattern just goes on)."""
    n = len(c0)
    far = 1e6

    def widths(nb: np.ndarray, along: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances px along the normal to the neighbour (nan: none) and on to the neighbour's neighbour."""
        t1, t2 = np.full(n, np.nan), np.full(n, np.nan)
        has = nb >= 0
        t1[has] = ((c0[nb[has]] - c0[has]) * normal[has]).sum(axis=1)
        nb2 = np.where(has, along[np.maximum(nb, 0)], -1)
        has2 = nb2 >= 0
        t2[has2] = ((c0[nb2[has2]] - c0[has2]) * normal[has2]).sum(axis=1)
        return np.abs(t1), np.abs(t2) - np.abs(t1), np.where(has, np.sign(t1), np.nan)

    wf1, wf2, sf = widths(fwd, fwd)
    wb1, wb2, sb = widths(back, back)
    # The side (+1: ahead along the normal) the forward neighbour is on; the backward one is on the other.
    plus_is_fwd = np.where(np.isfinite(sf), sf > 0, ~(sb > 0))
    wp1, wp2 = np.where(plus_is_fwd, wf1, wb1), np.where(plus_is_fwd, wf2, wb2)
    wm1, wm2 = np.where(plus_is_fwd, wb1, wf1), np.where(plus_is_fwd, wb2, wf2)

    def side(w1: np.ndarray, w2: np.ndarray, o1: np.ndarray, o2: np.ndarray) -> tuple[np.ndarray, ...]:
        """One side's edges given its widths (w1, w2) and the other side's (o1, o2): positions (distances px)
        of the first and second edge, whether each is a square edge (else the board's end) and exists."""
        ratio = lambda a, b: np.where(np.isfinite(a / b), np.clip(a / b, 0.8, 1.25), 1.0)  # noqa: E731
        has1, has2 = np.isfinite(w1), np.isfinite(w2)
        p1 = np.where(has1, w1, o1 * ratio(o1, o2))
        p2 = np.where(has2, w1 + w2, w1 + w1 * ratio(w1, o1))
        sq1, sq2 = has1, has2
        ex1, ex2 = has1 | (board_ends & np.isfinite(p1)), has1 & (has2 | board_ends)
        return np.where(np.isfinite(p1), p1, far), np.where(np.isfinite(p2), p2, far), sq1, sq2, ex1, ex2

    pp1, pp2, psq1, psq2, pex1, pex2 = side(wp1, wp2, wm1, wm2)
    mp1, mp2, msq1, msq2, mex1, mex2 = side(wm1, wm2, wp1, wp2)
    # Jumps in the direction of increasing d: the corner's own edge -1 -> +1; ahead +1 -> -1 (-2) at a square
    # edge or +1 -> 0 (-1) at the end, then -1 -> +1 (+2) or -1 -> 0 (+1); behind, read outward, the same.
    jp1 = np.where(pex1, np.where(psq1, -2.0, -1.0), 0.0)
    jp2 = np.where(pex2, np.where(psq2, 2.0, 1.0), 0.0)
    jm1 = np.where(mex1, np.where(msq1, -2.0, -1.0), 0.0)
    jm2 = np.where(mex2, np.where(msq2, 2.0, 1.0), 0.0)
    pos = np.column_stack([np.zeros(n), pp1, pp2, -mp1, -mp2])
    jump = np.column_stack([np.full(n, 2.0), jp1, jp2, jm1, jm2])
    # The value far behind: 0 past the end, else the checker's sign beyond the last edge modelled.
    end_m = (mex1 & ~msq1) | (mex2 & ~msq2)
    outer = np.where(end_m, 0.0, np.where(mex2, -1.0, np.where(mex1, 1.0, -1.0)))
    const = outer + 0.5 * jump.sum(axis=1)
    # The board's extent: 1 on it, 0 past an end.
    endp = np.where(pex1 & ~psq1, pp1, np.where(pex2 & ~psq2, pp2, far))
    endm = np.where(mex1 & ~msq1, mp1, np.where(mex2 & ~msq2, mp2, far))
    xjump = np.column_stack([np.where(endp < far, -1.0, 0.0), np.where(endm < far, 1.0, 0.0)])
    xconst = np.where(endm < far, 0.0, 1.0) + 0.5 * xjump.sum(axis=1)
    return (pos, jump, const), (np.column_stack([endp, -endm]), xjump, xconst)


def _rows(edges: tuple, idx: np.ndarray) -> tuple:
    """The edge layout of the corners `idx`."""
    return tuple(tuple(tuple(x[idx] for x in part) for part in line) for line in edges)


def _saddle_fit(grey: np.ndarray, corners: np.ndarray, board_xy: np.ndarray, sigma0_px: float = 1.0,
               radius_fraction: float = RADIUS_FRACTION, board_ends: bool = True,
               max_radius_px: float = MAX_RADIUS_PX) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """saddle_fit_with_width without the floating-point warnings guard."""
    img = np.asarray(grey, np.float64)
    h, w = img.shape
    c0 = np.asarray(corners, np.float64).reshape(-1, 2)
    n = len(c0)
    ((ax0, f0, b0), (ax1, f1, b1)), nearest = _neighbour_directions(c0, board_xy)
    r = np.clip(radius_fraction * np.where(np.isfinite(nearest), nearest, 2 * MIN_RADIUS_PX), MIN_RADIUS_PX,
                max(MIN_RADIUS_PX, min(MAX_RADIUS_PX, max_radius_px)))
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
    # vice versa.
    edges = tuple(_edge_layout(c0, np.column_stack([np.cos(theta[:, 2 + k]), np.sin(theta[:, 2 + k])]), fwd, back,
                               board_ends) for k, (fwd, back) in enumerate(((f1, b1), (f0, b0))))
    theta[:, 6] = np.log(max(float(sigma0_px), 0.5))
    # The grey levels and shading are linear given the geometry: start them by weighted least squares.
    # Twice: the white past the board's end enters as |b|, linear once the first solve has given b's sign.
    lin = [7, 8, 9, 10]
    for _ in range(2):
        _, J = _model(theta, q0, r, edges, True)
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
        pred, J = _model(theta[a], q0[a], r[a], _rows(edges, a), True)
        res = obs[a] - pred
        cost = (wgt[a] * res**2).sum(axis=1)
        # A step that raised the cost is undone and retried with more damping (one model evaluation a step).
        worse = cost > prev_cost[a]
        if worse.any():
            wa = a[worse]
            theta[wa] = prev_theta[wa]
            lam[wa] *= 10
            pred_w, J_w = _model(theta[wa], q0[wa], r[wa], _rows(edges, wa), True)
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
    pred, _ = _model(theta, q0, r, edges, False)
    final = (wgt * (obs - pred) ** 2).sum(axis=1)
    back = final > prev_cost
    theta[back] = prev_theta[back]
    shift = theta[:, :2]
    # Held: moved less than 1.5 px, had a board axis to start from, and saw most of its disc inside the image.
    ok = ((np.hypot(shift[:, 0], shift[:, 1]) < 1.5) & ~(none0 & none1) & (wgt.sum(axis=1) > 0.8 * np.pi * r**2)
          & np.isfinite(shift).all(axis=1))
    out = c0.copy()
    out[ok] += shift[ok]
    return out, ok, np.exp(np.clip(theta[:, 6], _LOG_SIGMA_MIN, _LOG_SIGMA_MAX))


def saddle_fit_with_width(grey: np.ndarray, corners: np.ndarray, board_xy: np.ndarray, sigma0_px: float = 1.0,
                          radius_fraction: float = RADIUS_FRACTION, board_ends: bool = True,
                          max_radius_px: float = MAX_RADIUS_PX) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """saddle_fit's corners (N, 2) px and held flags (N,), and each corner's fitted edge width (N,) px (the
    Gaussian sigma of its blurred edges; meaningful where the fit held)."""
    # A diverging corner's exponentials over- or underflow on the way to being flagged: not worth a warning.
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        return _saddle_fit(grey, corners, board_xy, sigma0_px, radius_fraction, board_ends, max_radius_px)


def saddle_fit(grey: np.ndarray, corners: np.ndarray, board_xy: np.ndarray, sigma0_px: float = 1.0,
               radius_fraction: float = RADIUS_FRACTION, board_ends: bool = True,
               max_radius_px: float = MAX_RADIUS_PX) -> tuple[np.ndarray, np.ndarray]:
    """Corners (N, 2) float64 px refined by the blurred-saddle model fit, and per corner whether the fit held
    (N,) bool (False: kept at the start, e.g. a disc off the image or a fit that walked > 1.5 px away).

    `corners` (N, 2) px start the fit (within ~1 px), `board_xy` (N, 2) their board coordinates (any unit) give
    each corner's grid neighbours, `sigma0_px` the starting edge width (edge_blur_px's measure),
    `radius_fraction` the disc radius per px of the corner's smallest neighbour distance (smaller on a ChArUco
    board, whose markers come close to the corners), `max_radius_px` the largest disc radius (px).
    """
    out, ok, _ = saddle_fit_with_width(grey, corners, board_xy, sigma0_px, radius_fraction, board_ends,
                                       max_radius_px)
    return out, ok
