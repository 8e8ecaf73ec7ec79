"""Print-ready calibration board PNG (chessboard or ChArUco) at a given DPI, with its `vslam calibrate` options.

usage: python calib/make_board.py chessboard --board 9x6 --square 0.025 -o board.png [--dpi 300]
       python calib/make_board.py charuco --board 7x5 --square 0.04 --marker 0.03 --dictionary DICT_4X4_50 -o b.png
Print at 100 % scale (no "fit to page") and measure one square with a ruler: pass that length as --square.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from vslam.calibration.boards import Board, parse_board_size
from vslam.errors import VslamError

INCH_M = 0.0254


def chessboard_image(cols: int, rows: int, square_px: int, margin_px: int) -> np.ndarray:
    """uint8 image of a chessboard with `cols` x `rows` INNER corners (one more square each way), white margin."""
    nx, ny = cols + 1, rows + 1
    squares = (np.add.outer(np.arange(ny), np.arange(nx)) % 2 == 0).astype(np.uint8)  # top-left square black
    board = np.where(np.kron(squares, np.ones((square_px, square_px), np.uint8)) == 1, 0, 255).astype(np.uint8)
    return cv2.copyMakeBorder(board, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)


def board_image(board: Board, dpi: int) -> np.ndarray:
    """uint8 image of `board` with squares of board.square_m at `dpi` and a one-square white margin."""
    square_px = int(round(board.square_m / INCH_M * dpi))
    if board.charuco:
        size = (board.cols * square_px + 2 * square_px, board.rows * square_px + 2 * square_px)
        return board.charuco_board().generateImage(size, marginSize=square_px)
    return chessboard_image(board.cols, board.rows, square_px, square_px)


def main(argv: list[str] | None = None) -> int:
    """Write the board PNG and print the matching `vslam calibrate` options; exit status 2 on a user error."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("kind", choices=["chessboard", "charuco"])
    p.add_argument("--board", required=True, help="chessboard: inner corners COLSxROWS; ChArUco: squares")
    p.add_argument("--square", type=float, required=True, help="square side in metres")
    p.add_argument("--marker", type=float, help="ChArUco marker side in metres")
    p.add_argument("--dictionary", default="DICT_4X4_50")
    p.add_argument("--dpi", type=int, default=300)
    p.add_argument("-o", "--out", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        cols, rows = parse_board_size(args.board)
        board = Board(cols, rows, args.square, charuco=args.kind == "charuco", marker_m=args.marker,
                      dictionary=args.dictionary)
    except VslamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    img = board_image(board, args.dpi)
    cv2.imwrite(str(args.out), img)
    w_cm, h_cm = (100 * INCH_M * s / args.dpi for s in (img.shape[1], img.shape[0]))
    square_mm = 1000 * INCH_M * round(args.square / INCH_M * args.dpi) / args.dpi  # after rounding to pixels
    opts = f"--board {cols}x{rows} --square {square_mm / 1000:.5g}"
    if board.charuco:
        opts += f" --charuco --marker {args.marker} --dictionary {args.dictionary}"
    print(f"wrote {args.out}: {img.shape[1]}x{img.shape[0]} px = {w_cm:.1f} x {h_cm:.1f} cm at {args.dpi} dpi, "
          f"square {square_mm:.2f} mm\n"
          f"calibrate with: vslam calibrate --left 'L/*.png' --right 'R/*.png' {opts} -o OUT")
    return 0


if __name__ == "__main__":
    sys.exit(main())
