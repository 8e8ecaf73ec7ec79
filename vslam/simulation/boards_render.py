"""Calibration boards (chessboard, ChArUco) seen by a known distorted stereo rig, with exact corner truth.

Rendering is an exact inverse mapping: every pixel corner and centre is undistorted (Newton on OpenCV's
k1 k2 p1 p2 k3 model, to 1e-12), its ray is cut with the board plane (a homography) and the board texture is read
there (analytic squares; the ChArUco texture at a resolution whose square edges fall on texel edges); pixels that
an edge crosses average 8x8 positions spread over the pixel (undistorted through the pixel's local derivative,
exact to ~1e-7 px), i.e. box anti-aliasing; 16x16 changes corners found in the images by < 0.003 px. Optics follow: vignetting, Gaussian defocus blur, sensor noise,
uint8 quantisation, JPEG. The true corners are the board corners projected by cv2.projectPoints with the same
K and distortion, so they are exact for the rendered geometry (pixel centres at integer coordinates, as OpenCV).
Conventions: R_cb, t_cb map board coordinates (metres, z = 0 on the board) into the left camera; the right camera
sees x_right = R x_left + T (cv2.stereoCalibrate's convention).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from vslam.calibration.boards import Board

# Grey levels (0..1) of the printed board and of the wall behind it.
_BLACK, _WHITE, _WALL = 0.1, 0.9, 0.5
# White border around the squares, in squares (detectors need a light frame around a chessboard).
_BORDER_SQUARES = 0.75
# ChArUco texture resolution: texels per square (square edges fall exactly on texel edges).
_CHARUCO_TEXELS = 120


@dataclass(frozen=True)
class RigTruth:
    """A known stereo rig: K (3x3, px) and D (5,) = k1 k2 p1 p2 k3 per camera, x_right = R x_left + T (metres)."""

    K_left: np.ndarray
    D_left: np.ndarray
    K_right: np.ndarray
    D_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]  # (width, height) px

    @property
    def baseline_m(self) -> float:
        """|T| in metres."""
        return float(np.linalg.norm(self.T))

    def camera(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """(K, D) of 'left' or 'right'."""
        return (self.K_left, self.D_left) if side == "left" else (self.K_right, self.D_right)


def default_rig(image_size: tuple[int, int] = (800, 600)) -> RigTruth:
    """A plausible wide-angle stereo rig (barrel distortion, 0.10 m baseline, slightly converged) of `image_size`."""
    w, h = image_size
    s = w / 800.0
    K_l = np.array([[700.0 * s, 0, 0.5 * w + 6.3 * s], [0, 698.5 * s, 0.5 * h - 4.1 * s], [0, 0, 1]])
    K_r = np.array([[704.0 * s, 0, 0.5 * w - 5.2 * s], [0, 703.0 * s, 0.5 * h + 3.7 * s], [0, 0, 1]])
    D_l = np.array([-0.26, 0.09, 4e-4, -3e-4, -0.015])
    D_r = np.array([-0.24, 0.07, -2e-4, 5e-4, -0.010])
    R = cv2.Rodrigues(np.radians([0.6, -1.5, 0.3]))[0]
    T = np.array([-0.100, 0.0012, 0.0015])
    return RigTruth(K_l, D_l, K_r, D_r, R, T, (int(w), int(h)))


@dataclass(frozen=True)
class Optics:
    """Image degradations: defocus blur sigma (px), sensor noise sigma (grey levels), vignetting (fractional loss
    of light at the image corner), JPEG quality (100 = stored losslessly)."""

    blur_px: float = 0.0
    noise_grey: float = 0.0
    vignetting: float = 0.0
    jpeg_quality: int = 100


@dataclass
class BoardView:
    """One stereo view of a board: uint8 images, the true corners (N, 2) px of every board corner id, the pose."""

    left: np.ndarray
    right: np.ndarray
    corners_left: np.ndarray
    corners_right: np.ndarray
    R_cb: np.ndarray
    t_cb: np.ndarray
    clean: dict = field(default_factory=dict, repr=False)  # float renders before optics, for re-use


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, D: np.ndarray, iters: int = 30) -> tuple[np.ndarray,
                                                                                                      np.ndarray]:
    """Undistorted normalised coordinates of distorted ones (same shapes) under OpenCV's k1 k2 p1 p2 k3 model.

    Newton's method with the model's exact 2x2 Jacobian, started at the distorted point, until the step is below
    1e-12 (the inverse is unique inside the image for the monotone models a lens has).
    """
    k1, k2, p1, p2, k3 = (float(v) for v in D[:5])
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        c = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        d = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        det = a * d - b * c
        dx = (d * fx - b * fy) / det
        dy = (a * fy - c * fx) / det
        x -= dx
        y -= dy
        if max(float(np.abs(dx).max()), float(np.abs(dy).max())) < 1e-12:
            break
    return x, y


def _undistort_pixels(K: np.ndarray, D: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates of pixel positions u, v (any shape) of a camera K, D."""
    yd = (v - K[1, 2]) / K[1, 1]
    xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    return undistort_normalized(xd, yd, D)


@lru_cache(maxsize=4)
def _pixel_rays(K_key: tuple, D_key: tuple, size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Per camera: undistorted normalised coordinates of the pixel corners (H+1, W+1), centres (H, W) and the
    derivative of the undistortion at each centre (4 arrays (H, W): dx/du, dx/dv, dy/du, dy/dv)."""
    K, D = np.array(K_key).reshape(3, 3), np.array(D_key)
    w, h = size
    uc, vc = np.meshgrid(np.arange(w + 1) - 0.5, np.arange(h + 1) - 0.5)
    xc, yc = _undistort_pixels(K, D, uc, vc)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x, y = _undistort_pixels(K, D, u, v)
    # Central differences over +-0.5 px: the third derivative of a lens's undistortion makes this exact to ~1e-7 px.
    xr, yr = _undistort_pixels(K, D, u + 0.5, v)
    xl, yl = _undistort_pixels(K, D, u - 0.5, v)
    xd, yd = _undistort_pixels(K, D, u, v + 0.5)
    xu, yu = _undistort_pixels(K, D, u, v - 0.5)
    out = {"xc": xc, "yc": yc, "x": x, "y": y, "xu": xr - xl, "xv": xd - xu, "yu": yr - yl, "yv": yd - yu}
    for a in out.values():
        a.flags.writeable = False
    return out


def _board_at(Hinv: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Board coordinates X, Y (metres) where normalised rays (x, y, 1) meet the board, and w (> 0: in front)."""
    w = Hinv[2, 0] * x + Hinv[2, 1] * y + Hinv[2, 2]
    X = (Hinv[0, 0] * x + Hinv[0, 1] * y + Hinv[0, 2]) / w
    Y = (Hinv[1, 0] * x + Hinv[1, 1] * y + Hinv[1, 2]) / w
    return X, Y, w


@lru_cache(maxsize=8)
def _charuco_texture(board: Board) -> tuple[np.ndarray, int]:
    """ChArUco board image (float32 0..1) with _CHARUCO_TEXELS texels per square and its margin in texels."""
    t = _CHARUCO_TEXELS
    margin = int(round(_BORDER_SQUARES * t))
    img = board.charuco_board().generateImage((board.cols * t + 2 * margin, board.rows * t + 2 * margin),
                                              marginSize=margin)
    return (img.astype(np.float32) / 255.0), margin


def board_reflectance(board: Board, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Grey level 0..1 of the board (and the wall around it) at board coordinates X, Y (metres), same shape."""
    s = board.square_m
    if board.charuco:
        tex, margin = _charuco_texture(board)
        tx = np.floor(X / s * _CHARUCO_TEXELS + margin).astype(np.int64)
        ty = np.floor(Y / s * _CHARUCO_TEXELS + margin).astype(np.int64)
        inside = (tx >= 0) & (ty >= 0) & (tx < tex.shape[1]) & (ty < tex.shape[0])
        val = tex[np.clip(ty, 0, tex.shape[0] - 1), np.clip(tx, 0, tex.shape[1] - 1)]
        out = _BLACK + (_WHITE - _BLACK) * val
        return np.where(inside, out, _WALL).astype(np.float32)
    cols, rows = board.inner_size
    # Squares cover [-s, cols*s] x [-s, rows*s] around the inner corners; the first square is black.
    i = np.floor(X / s).astype(np.int64) + 1
    j = np.floor(Y / s).astype(np.int64) + 1
    squares = (i >= 0) & (i <= cols) & (j >= 0) & (j <= rows)
    b = _BORDER_SQUARES * s
    paper = (X >= -s - b) & (X <= cols * s + b) & (Y >= -s - b) & (Y <= rows * s + b)
    black = squares & ((i + j) % 2 == 0)
    return np.where(black, _BLACK, np.where(paper, _WHITE, _WALL)).astype(np.float32)


def board_outline(board: Board) -> np.ndarray:
    """Board-frame corners (4, 3) metres of the paper (squares plus white border)."""
    s, b = board.square_m, _BORDER_SQUARES * board.square_m
    if board.charuco:
        x0, y0, x1, y1 = -b, -b, board.cols * s + b, board.rows * s + b
    else:
        c, r = board.inner_size
        x0, y0, x1, y1 = -s - b, -s - b, c * s + b, r * s + b
    return np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], np.float64)


def project_board(points: np.ndarray, R_cb: np.ndarray, t_cb: np.ndarray, K: np.ndarray,
                  D: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) float64 of board points (N, 3) metres under pose (R_cb, t_cb) with K, D."""
    px, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), cv2.Rodrigues(R_cb)[0],
                              np.asarray(t_cb, np.float64), K, D)
    return px.reshape(-1, 2)


def right_pose(rig: RigTruth, R_cb: np.ndarray, t_cb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Board pose in the right camera from the board pose in the left one."""
    return rig.R @ R_cb, rig.R @ t_cb + rig.T


def render_clean(board: Board, K: np.ndarray, D: np.ndarray, size: tuple[int, int], R_cb: np.ndarray,
                 t_cb: np.ndarray, supersample: int = 8) -> np.ndarray:
    """Noise-free float32 image (H, W), grey 0..1 reflectance, of the board at pose (R_cb, t_cb) seen with K, D.

    A pixel whose four corners and centre see one grey level (and whose neighbours do too) is that level; the
    others (edges, corners, markers) average `supersample`^2 positions spread over the pixel.
    """
    rays = _pixel_rays(tuple(np.ravel(K)), tuple(np.ravel(D)), tuple(size))
    # Ray (x, y, 1) meets the plane z_b = 0 where [X, Y, 1] ~ H^-1 [x, y, 1], H = [r1 r2 t].
    Hinv = np.linalg.inv(np.column_stack([R_cb[:, 0], R_cb[:, 1], t_cb]))

    def shade(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        X, Y, w = _board_at(Hinv, x, y)
        return np.where(w > 0, board_reflectance(board, X, Y), np.float32(_WALL))

    corner = shade(rays["xc"], rays["yc"])
    centre = shade(rays["x"], rays["y"])
    # A straight edge through a pixel separates its corners; the centre catches a junction whose four corners
    # fall in like-coloured quadrants, and the one-pixel dilation anything that ends inside a pixel.
    lo = np.minimum(np.minimum(corner[:-1, :-1], corner[1:, :-1]), np.minimum(corner[:-1, 1:], corner[1:, 1:]))
    hi = np.maximum(np.maximum(corner[:-1, :-1], corner[1:, :-1]), np.maximum(corner[:-1, 1:], corner[1:, 1:]))
    mixed = (np.minimum(lo, centre) != np.maximum(hi, centre)).astype(np.uint8)
    mixed = cv2.dilate(mixed, np.ones((3, 3), np.uint8)).astype(bool)
    img = centre.astype(np.float32)
    rows, cols = np.nonzero(mixed)
    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    du, dv = (a.ravel() for a in np.meshgrid(offs, offs))
    for k in range(0, len(rows), 20000):
        r, c = rows[k:k + 20000], cols[k:k + 20000]
        x = rays["x"][r, c][:, None] + rays["xu"][r, c][:, None] * du + rays["xv"][r, c][:, None] * dv
        y = rays["y"][r, c][:, None] + rays["yu"][r, c][:, None] * du + rays["yv"][r, c][:, None] * dv
        img[r, c] = shade(x, y).mean(axis=1)
    return img


def apply_board_optics(clean: np.ndarray, optics: Optics, rng: np.random.Generator,
                       exposure: float = 230.0) -> np.ndarray:
    """uint8 image from a clean reflectance image: vignetting, Gaussian blur, noise, quantisation, JPEG."""
    h, w = clean.shape
    img = clean * np.float32(exposure)
    if optics.vignetting > 0:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        img = img * (1.0 - np.float32(optics.vignetting) * r2)
    if optics.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), optics.blur_px, borderType=cv2.BORDER_REFLECT)
    if optics.noise_grey > 0:
        img = img + rng.normal(0.0, optics.noise_grey, img.shape).astype(np.float32)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if optics.jpeg_quality < 100:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(optics.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


def sample_board_poses(board: Board, rig: RigTruth, n: int, square_px: float, rng: np.random.Generator,
                       max_tilt_deg: float = 40.0, edge_px: float = 4.0,
                       max_tries: int = 20000) -> list[tuple[np.ndarray, np.ndarray]]:
    """`n` random board poses (R_cb, t_cb) in the left camera, the board's squares about `square_px` px wide
    (+-20 % between views), tilted 10..max_tilt_deg about a random in-plane axis, the whole paper inside both
    images by `edge_px`; raises RuntimeError if the board cannot be placed (too big for the image)."""
    K = rig.K_left
    f = 0.5 * (K[0, 0] + K[1, 1])
    outline = board_outline(board)
    centre = outline.mean(axis=0)
    w, h = rig.image_size
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(max_tries):
        if len(poses) == n:
            break
        z = f * board.square_m / (square_px * rng.uniform(0.8, 1.2))
        tilt = np.radians(rng.uniform(10.0, max_tilt_deg))
        axis_angle = rng.uniform(0, 2 * np.pi)
        roll = np.radians(rng.uniform(-20, 20))
        R_tilt = cv2.Rodrigues(tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0]))[0]
        R_roll = cv2.Rodrigues(np.array([0.0, 0.0, roll]))[0]
        R_cb = R_tilt @ R_roll
        target = np.array([rng.uniform(-0.45, 0.45) * w / f * z, rng.uniform(-0.45, 0.45) * h / f * z, z])
        t_cb = target - R_cb @ centre
        ok = True
        for Rk, tk, (Kc, Dc) in ((R_cb, t_cb, rig.camera("left")),
                                 (*right_pose(rig, R_cb, t_cb), rig.camera("right"))):
            cam = outline @ Rk.T + tk
            if np.any(cam[:, 2] <= 0.05):
                ok = False
                break
            # Straight paper edges bow under distortion: check points along them, not just the four corners.
            t = np.linspace(0, 1, 9)[:, None]
            edge = np.vstack([outline[k] + t * (outline[(k + 1) % 4] - outline[k]) for k in range(4)])
            px = project_board(edge, Rk, tk, Kc, Dc)
            if (px[:, 0].min() < edge_px or px[:, 1].min() < edge_px or px[:, 0].max() > w - 1 - edge_px
                    or px[:, 1].max() > h - 1 - edge_px):
                ok = False
                break
        if ok:
            poses.append((R_cb, t_cb))
    if len(poses) < n:
        raise RuntimeError(f"could place only {len(poses)} of {n} boards of {square_px} px squares in "
                           f"{w}x{h} images; use a smaller board or smaller squares")
    return poses


def render_board_view(board: Board, rig: RigTruth, R_cb: np.ndarray, t_cb: np.ndarray, optics: Optics,
                      rng: np.random.Generator, supersample: int = 8) -> BoardView:
    """One stereo view of the board at (R_cb, t_cb) in the left camera, with its true corners."""
    obj = board.object_points().astype(np.float64)
    Rr, tr = right_pose(rig, R_cb, t_cb)
    clean = {
        "left": render_clean(board, rig.K_left, rig.D_left, rig.image_size, R_cb, t_cb, supersample),
        "right": render_clean(board, rig.K_right, rig.D_right, rig.image_size, Rr, tr, supersample),
    }
    return BoardView(
        left=apply_board_optics(clean["left"], optics, rng),
        right=apply_board_optics(clean["right"], optics, rng),
        corners_left=project_board(obj, R_cb, t_cb, rig.K_left, rig.D_left),
        corners_right=project_board(obj, Rr, tr, rig.K_right, rig.D_right),
        R_cb=R_cb, t_cb=t_cb, clean=clean,
    )


def with_optics(view: BoardView, optics: Optics, rng: np.random.Generator) -> BoardView:
    """The same view (geometry, truth) under other optics, from its stored clean renders."""
    return BoardView(apply_board_optics(view.clean["left"], optics, rng),
                     apply_board_optics(view.clean["right"], optics, rng),
                     view.corners_left, view.corners_right, view.R_cb, view.t_cb, view.clean)


def board_for_square_px(square_px: float, image_size: tuple[int, int], charuco: bool = False,
                        fill: float = 0.55) -> Board:
    """A board whose squares at `square_px` px span about `fill` of the image width (7..25 squares across, rows
    about 0.7 of the columns, at least 5), with squares of square_px/700 m (near 1 m from a 700 px camera)."""
    n_sq = int(np.clip(round(fill * image_size[0] / square_px), 7, 25))
    rows = max(5, int(round(0.7 * n_sq)))
    square_m = round(square_px / 700.0, 5)
    if charuco:
        return Board(n_sq, rows, square_m, charuco=True, marker_m=0.75 * square_m, dictionary="DICT_5X5_1000")
    return Board(n_sq - 1, rows - 1, square_m)


def image_size_for_square_px(square_px: float) -> tuple[int, int]:
    """Image size (width, height) at which board_for_square_px's board fits tilted: 800x600, 1280x960 past 60 px."""
    return (800, 600) if square_px <= 60 else (1280, 960)


def render_board_set(board: Board, rig: RigTruth, n: int, square_px: float, optics: Optics, seed: int = 0,
                     supersample: int = 8, max_tilt_deg: float = 40.0) -> list[BoardView]:
    """`n` random stereo views (seeded) of the board with squares about `square_px` px, rendered with `optics`."""
    rng = np.random.default_rng(seed)
    poses = sample_board_poses(board, rig, n, square_px, rng, max_tilt_deg=max_tilt_deg)
    return [render_board_view(board, rig, R, t, optics, rng, supersample) for R, t in poses]
