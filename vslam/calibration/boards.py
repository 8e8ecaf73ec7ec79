"""Calibration boards (chessboard, ChArUco): their 3-D corner layout and sub-pixel corner detection in grey images."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import cv2
import numpy as np

from vslam.calibration.corner_refinement import choose_refinement
from vslam.errors import VslamError

# Sub-pixel refinement stops after 100 iterations or a 1e-4 px step.
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
# Probing board sizes only (find_chessboard(fast=True)): a fixed cornerSubPix half-window of half the smallest
# corner spacing. Calibration itself chooses the window per view (corner_refinement.choose_refinement).
_SUBPIX_WINDOW_FRACTION = 0.5
_SUBPIX_WINDOW_MAX = 15
# A ChArUco view needs this many corners to constrain a homography-based initial pose well.
MIN_CHARUCO_CORNERS = 6


@dataclass(frozen=True)
class Board:
    """A planar calibration target; `cols` x `rows` count inner corners (chessboard) or squares (ChArUco), metres."""

    cols: int
    rows: int
    square_m: float
    charuco: bool = False
    marker_m: float | None = None
    dictionary: str = "DICT_4X4_50"
    legacy_charuco: bool = False

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise VslamError(f"--board {self.cols}x{self.rows}: a board needs at least 2x2 corners/squares")
        if not self.square_m > 0:
            raise VslamError(f"--square {self.square_m}: the square size must be a positive length in metres")
        if self.charuco:
            if self.marker_m is None or not 0 < self.marker_m < self.square_m:
                raise VslamError(
                    f"--marker {self.marker_m}: a ChArUco board needs a marker size in metres smaller than the "
                    f"square size {self.square_m}"
                )
            if not hasattr(cv2.aruco, self.dictionary):
                names = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
                raise VslamError(f"--dictionary {self.dictionary}: unknown ArUco dictionary; one of {names}")

    @property
    def inner_size(self) -> tuple[int, int]:
        """(columns, rows) of inner chessboard corners."""
        return (self.cols - 1, self.rows - 1) if self.charuco else (self.cols, self.rows)

    def describe(self) -> str:
        """Human-readable board description for messages and reports."""
        if self.charuco:
            return (
                f"ChArUco {self.cols}x{self.rows} squares, square {self.square_m} m, marker {self.marker_m} m, "
                f"{self.dictionary}"
            )
        return f"chessboard {self.cols}x{self.rows} inner corners, square {self.square_m} m"

    def object_points(self) -> np.ndarray:
        """Board-frame coordinates (N, 3) float32 in metres of all inner corners, indexed by corner id."""
        if self.charuco:
            return np.asarray(self.charuco_board().getChessboardCorners(), dtype=np.float32).reshape(-1, 3)
        c, r = self.inner_size
        grid = np.mgrid[0:c, 0:r].T.reshape(-1, 2).astype(np.float32) * np.float32(self.square_m)
        return np.hstack([grid, np.zeros((c * r, 1), np.float32)])

    def charuco_board(self) -> "cv2.aruco.CharucoBoard":
        """The OpenCV ChArUco board object of this description."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, float(self.marker_m), dictionary)
        board.setLegacyPattern(self.legacy_charuco)
        return board

    def with_size(self, cols: int, rows: int) -> "Board":
        """The same board with another corner/square count."""
        return Board(cols, rows, self.square_m, self.charuco, self.marker_m, self.dictionary, self.legacy_charuco)


@dataclass
class Detection:
    """Board corners found in one image: pixel positions (N, 2) float32 and their corner ids (N,) into object_points,
    with the record of how they were refined (corner_refinement.choose_refinement's; empty when not chosen)."""

    corners: np.ndarray
    ids: np.ndarray
    refinement: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)


def parse_board_size(text: str) -> tuple[int, int]:
    """(cols, rows) from a 'COLSxROWS' string such as '9x6'."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX*,]\s*(\d+)\s*", text)
    if not m:
        raise VslamError(f"--board {text!r}: expected COLSxROWS, e.g. 9x6 (inner corners of a chessboard)")
    return int(m.group(1)), int(m.group(2))


def _subpix_half_window(corners: np.ndarray, size: tuple[int, int]) -> int:
    """cornerSubPix half-window in pixels from the smallest spacing between grid neighbours."""
    grid = corners.reshape(size[1], size[0], 2)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2).min()
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2).min()
    return int(np.clip(round(_SUBPIX_WINDOW_FRACTION * min(dx, dy)), 2, _SUBPIX_WINDOW_MAX))


def refine_chessboard(grey: np.ndarray, corners: np.ndarray, size: tuple[int, int],
                      sb: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Sub-pixel corners (N, 2) float32 from the detector's (N, 2) in a uint8 grey image, and what was chosen:
    the cornerSubPix window (or the sector detector's corners `sb`, same order) whose corners fit the board best."""
    c, r = size
    grid = np.mgrid[0:c, 0:r].T.reshape(-1, 2).astype(np.float64)
    return choose_refinement(grey, corners, grid, {"sb": sb} if sb is not None else None)


def find_chessboard(grey: np.ndarray, size: tuple[int, int], fast: bool = False,
                    info: dict | None = None) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 2) float32 of a `size`=(cols, rows) chessboard in a uint8 grey image, or None.

    The quad detector and the sector detector both look; the corners are refined by the candidate that fits the
    board best (corner_refinement), and the choice is stored in `info` when given. `fast`: quad detector only,
    fast check, one fixed window (for probing board sizes).
    """
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, quad = cv2.findChessboardCorners(grey, size, flags=flags | (cv2.CALIB_CB_FAST_CHECK if fast else 0))
    if fast:
        if not ok:
            return None
        w = _subpix_half_window(quad, size)
        return cv2.cornerSubPix(grey, quad, (w, w), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)
    quad = quad.reshape(-1, 2) if ok else None
    # The sector-based detector finds boards the quad detector misses (blur, strong perspective), and its corners
    # are the better ones on small blurred squares.
    ok, sb = cv2.findChessboardCornersSB(
        grey, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    )
    sb = sb.reshape(-1, 2).astype(np.float32) if ok else None
    if quad is None and sb is None:
        return None
    # The sector detector's corners are the better start for cornerSubPix (the quad detector's can be pixels off
    # on blurred boards) and keep every candidate in one corner order.
    corners, chosen = refine_chessboard(grey, sb if sb is not None else quad, size, sb)
    chosen["detector"] = "findChessboardCornersSB" if sb is not None else "findChessboardCorners"
    if info is not None:
        info.update(chosen)
    return corners


def find_charuco(grey: np.ndarray, board: Board, refine: bool = True) -> Detection | None:
    """ChArUco corners and ids found in a uint8 grey image, or None when too few are seen; refined by the
    candidate that fits the board best (the detector's own corners or a cornerSubPix window) unless not `refine`."""
    cb = board.charuco_board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(grey)
    # Corners along one line give no homography: calibrateCamera would fail on such a view.
    if ids is None or len(ids) < MIN_CHARUCO_CORNERS or cb.checkCharucoCornersCollinear(ids):
        return None
    corners = np.asarray(corners, np.float32).reshape(-1, 2)
    ids = np.asarray(ids, np.int32).ravel()
    if not refine:
        return Detection(corners, ids)
    xy = board.object_points()[ids, :2].astype(np.float64)
    refined, info = choose_refinement(grey, corners, xy, {"charuco": corners})
    info["detector"] = "CharucoDetector"
    return Detection(refined, ids, info)


def detect_board(grey: np.ndarray, board: Board) -> Detection | None:
    """The board's corners in a uint8 grey image (sub-pixel, with ids), or None if the board is not found."""
    if board.charuco:
        return find_charuco(grey, board)
    info: dict = {}
    corners = find_chessboard(grey, board.inner_size, info=info)
    if corners is None:
        return None
    return Detection(corners, np.arange(len(corners), dtype=np.int32), info)


def candidate_sizes(board: Board) -> list[tuple[int, int]]:
    """Nearby board sizes a user may have meant (off by one in either count, or counted squares), nearest first."""
    c, r = board.cols, board.rows
    # A chessboard is found whichever way round its size is given; a ChArUco board only the right way round.
    out: list[tuple[int, int]] = [(r, c)] if board.charuco and r != c else []
    for dc, dr in [(-1, -1), (1, 1), (-1, 0), (0, -1), (1, 0), (0, 1), (-1, 1), (1, -1), (-2, -2), (2, 2)]:
        cand = (c + dc, r + dr)
        if min(cand) >= 2 and cand not in out and cand != (c, r):
            out.append(cand)
    return out


def probe_board_size(grey: np.ndarray, board: Board) -> tuple[int, int] | None:
    """A nearby (cols, rows) at which the board IS found in this grey image, or None; for error messages."""
    candidates = candidate_sizes(board)
    if board.charuco:
        # Markers decode whatever the size; the corner interpolation only works at the right size.
        return next((c for c in candidates if find_charuco(grey, board.with_size(*c), refine=False) is not None),
                    None)
    # The sector detector fails fast (about 0.07 s at 640x512), the quad detector finds more boards but fails slowly
    # (about 0.3 s): try all sizes with the first before the second.
    for cols, rows in candidates:
        if cv2.findChessboardCornersSB(grey, (cols, rows), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)[0]:
            return cols, rows
    for cols, rows in candidates:
        if find_chessboard(grey, (cols, rows), fast=True) is not None:
            return cols, rows
    return None


# Dictionaries tried when a ChArUco board is not found: the smallest of each family (the larger ones of a family
# contain the same first markers), the original ArUco set and the common AprilTag family.
_PROBE_DICTIONARIES = ("DICT_4X4_50", "DICT_5X5_50", "DICT_6X6_50", "DICT_7X7_50", "DICT_ARUCO_ORIGINAL",
                       "DICT_APRILTAG_36h11")


def probe_dictionary(grey: np.ndarray, board: Board, min_markers: int = 4) -> str | None:
    """Another ArUco dictionary whose markers (at least `min_markers`) are found in the grey image, or None."""
    for name in _PROBE_DICTIONARIES:
        if name == board.dictionary:
            continue
        detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        _, ids, _ = detector.detectMarkers(grey)
        if ids is not None and len(ids) >= min_markers:
            return name
    return None


def align_corner_order(left: Detection, right: Detection, board: Board) -> Detection:
    """`right` with its chessboard corner order reversed when it runs opposite to `left` (180-degree ambiguity)."""
    if board.charuco or len(left) != len(right):
        return right
    # Both cameras of a rig see the board from similar directions, so the first->last corner vectors agree in sign.
    dl = left.corners[-1] - left.corners[0]
    dr = right.corners[-1] - right.corners[0]
    if float(dl @ dr) < 0:
        return Detection(right.corners[::-1].copy(), right.ids, right.refinement)
    return right
