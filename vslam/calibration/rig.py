"""Calibrate a stereo rig from two image globs: detect boards, calibrate, write calib.yaml, calib.txt and the report."""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vslam.calibration.boards import Board, Detection, detect_board, probe_board_size, probe_dictionary
from vslam.calibration.calib_file import write_kitti_calib_txt
from vslam.calibration.images import check_size, display_names, pair_images, read_grey
from vslam.calibration.report import build_report, write_report_json, write_rectified_pair
from vslam.calibration.stereo import MIN_PAIRS, StereoResult, calibrate_stereo
from vslam.datasets.calib_yaml import write_calib_yaml
from vslam.errors import VslamError

# When the first pair shows no board, check at once whether a nearby board size is found (a wrong --board makes
# every detection fail slowly, so telling the user early saves minutes on a large set).
_PROBE_AFTER = 1
_MAX_NAMES = 40


@dataclass
class PairDetections:
    """Board detections of all image pairs (None where not found) and the common image size (width, height)."""

    pairs: list[tuple[Path, Path]]
    left: list[Detection | None]
    right: list[Detection | None]
    image_size: tuple[int, int]


def _size_hint(board: Board, grey: np.ndarray, name: str) -> str:
    """'; ... use --board 8x5' when a nearby board size (ChArUco: or another dictionary) is detected, else ''."""
    found = probe_board_size(grey, board)
    if found is None and board.charuco:
        other = probe_dictionary(grey, board)
        return f"; {other} markers ARE found in {name}: use --dictionary {other}" if other else ""
    if found is None:
        return ""
    unit = "squares" if board.charuco else "inner corners"
    return (
        f"; a {found[0]}x{found[1]} board IS found in {name}: use --board {found[0]}x{found[1]} "
        f"(--board counts {unit})"
    )


def _names(names: list[str]) -> str:
    """Comma-separated file names, shortened after _MAX_NAMES."""
    more = f" and {len(names) - _MAX_NAMES} more" if len(names) > _MAX_NAMES else ""
    return ", ".join(names[:_MAX_NAMES]) + more


def detect_pairs(
    left_glob: str | list[str], right_glob: str | list[str], board: Board, progress: bool = True
) -> PairDetections:
    """Find the board in every image pair of the two globs (paired by sorted order), checking the image sizes."""
    pairs = pair_images(left_glob, right_glob)
    left: list[Detection | None] = []
    right: list[Detection | None] = []
    size = None
    first = None
    for k, (lp, rp) in enumerate(tqdm(pairs, desc="detecting boards", unit="pair", disable=not progress)):
        gl = read_grey(lp)
        if size is None:
            size, first = check_size(gl, lp, None, None), lp
        check_size(gl, lp, size, first)
        gr = read_grey(rp)
        check_size(gr, rp, size, first)
        left.append(detect_board(gl, board))
        right.append(detect_board(gr, board))
        if k + 1 == _PROBE_AFTER and all(d is None for d in left + right):
            hint = _size_hint(board, gl, lp.name) or _size_hint(board, gr, rp.name)
            if hint:
                raise VslamError(f"{board.describe()}: not found in {lp} nor {rp}" + hint)
    return PairDetections(pairs, left, right, size)


def check_enough(det: PairDetections, board: Board, min_pairs: int) -> None:
    """VslamError naming the images without a board when fewer than `min_pairs` pairs have it in both images."""
    both = sum(a is not None and b is not None for a, b in zip(det.left, det.right))
    if both >= min_pairs:
        return
    if both == len(det.pairs):
        raise VslamError(
            f"only {len(det.pairs)} image pairs given (first {det.pairs[0][0]}); need at least {min_pairs}: take "
            f"more pictures of the board (15-30 pairs, all over the image, tilted) or lower --min-pairs"
        )
    lnames, rnames = display_names(det.pairs)
    failed = [(path, name) for k, (lp, rp) in enumerate(det.pairs)
              for path, name, d in ((lp, lnames[k], det.left[k]), (rp, rnames[k], det.right[k])) if d is None]
    hint = _size_hint(board, read_grey(failed[0][0]), failed[0][1])
    raise VslamError(
        f"{board.describe()}: found in both images of only {both} of {len(det.pairs)} pairs (need at least "
        f"{min_pairs}); not found in: {_names([n for _, n in failed])}{hint}. Check --board (inner corners for a chessboard), "
        f"lighting and focus, and that the whole board is in view of both cameras"
    )


def calibrate_rig(
    left_glob: str | list[str], right_glob: str | list[str], board: Board, out_dir: Path, drop_worst: int = 0,
    refine_intrinsics: bool = False, min_pairs: int = MIN_PAIRS, progress: bool = True,
) -> tuple[StereoResult, dict]:
    """Calibrate; write OUT/calib.yaml, calib.txt, report.json, rectified_pair.png; return the result and report."""
    det = detect_pairs(left_glob, right_glob, board, progress=progress)
    check_enough(det, board, min_pairs)
    result = calibrate_stereo(board, det.left, det.right, det.image_size, refine_intrinsics=refine_intrinsics,
                              drop_worst=drop_worst, min_pairs=min_pairs)
    report = build_report(result, board, det.pairs, [d is not None for d in det.left],
                          [d is not None for d in det.right], refine_intrinsics, det.left, det.right)
    calib = result.calibration
    calib.extra = {
        "rms_left_px": report["rms_left_px"],
        "rms_right_px": report["rms_right_px"],
        "board": board.describe(),
        "square_m": board.square_m,
        "pairs_used": report["pairs_used"],
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_calib_yaml(out_dir / "calib.yaml", calib)
    write_kitti_calib_txt(out_dir / "calib.txt", calib)
    # The pair with the median stereo error shows a typical view, not the best or worst one.
    stereo_err = (result.per_view_stereo_px**2).mean(axis=1)
    lp, rp = det.pairs[result.used[int(np.argsort(stereo_err, kind="stable")[len(stereo_err) // 2])]]
    write_rectified_pair(out_dir / "rectified_pair.png", calib, read_grey(lp), read_grey(rp))
    report["rectified_pair_image"] = {"file": "rectified_pair.png", "left": str(lp), "right": str(rp)}
    write_report_json(out_dir / "report.json", report)
    return result, report
