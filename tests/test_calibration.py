"""Stereo calibration (`vslam calibrate`): the reference chessboard set, a synthetic ChArUco rig, files and errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import ROOT, data_path
from vslam.calibration.boards import Board, Detection, detect_board, parse_board_size
from vslam.calibration.calib_file import read_kitti_cam_to_cam, read_kitti_calib_txt
from vslam.calibration import rig as rig_module
from vslam.calibration.rig import detect_pairs
from vslam.calibration.stereo import calibrate_stereo, outlier_threshold, rectified_vertical_errors
from vslam.cli import main as cli_main
from vslam.datasets.calib_yaml import read_calib_yaml, write_calib_yaml
from vslam.errors import VslamError

CHESS = ("stereo_calibration", "chessboard_9x6_640x512")
SQUARE_M = 0.0239


def _angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a 3x3 rotation matrix in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _vec_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two 3-vectors in degrees."""
    a, b = np.ravel(a), np.ravel(b)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.fixture(scope="module")
def chess_dir() -> Path:
    return data_path(*CHESS)


@pytest.fixture(scope="module")
def chess_detections(chess_dir: Path):
    """Board detections of the reference set (reused by tests that calibrate with other options)."""
    return detect_pairs(str(chess_dir / "left*.jpg"), str(chess_dir / "right*.jpg"),
                        Board(9, 6, SQUARE_M), progress=False)


@pytest.fixture(scope="module")
def chess_run(chess_dir: Path, chess_detections, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One end-to-end `vslam calibrate` run on the reference set; returns its output folder.

    The board detection is the slow part (about 1 s per image) and is deterministic: the run's own detect_pairs
    call, on the same globs and board, returns chess_detections (that same function on the same files) instead
    of detecting every image a second time.
    """
    out = tmp_path_factory.mktemp("calib_chess")
    real = rig_module.detect_pairs
    same = (str(chess_dir / "left*.jpg"), str(chess_dir / "right*.jpg"), Board(9, 6, SQUARE_M))
    calls = []

    def detect_once(left, right, board, progress=True):
        # The CLI hands on its --left / --right arguments as lists of globs.
        key = (*(g[0] if isinstance(g, list) and len(g) == 1 else g for g in (left, right)), board)
        calls.append(key)
        return chess_detections if key == same else real(left, right, board, progress)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rig_module, "detect_pairs", detect_once)
        rc = cli_main(["calibrate", "--left", same[0], "--right", same[1], "--board", "9x6", "--square",
                       str(SQUARE_M), "--quiet", "-o", str(out)])
    assert rc == 0
    assert calls == [same]  # the CLI detected exactly these images with exactly this board
    return out


@pytest.fixture(scope="module")
def report(chess_run: Path) -> dict:
    return json.loads((chess_run / "report.json").read_text())


def test_all_pairs_detected_and_rms(report: dict) -> None:
    assert report["pairs_detected"] == 25 and report["pairs_used"] == 25
    assert report["rms_px"] <= 0.20  # issue 14: no regression past 0.20 px on this set (0.163 measured)
    assert report["rms_left_px"] <= 0.25 and report["rms_right_px"] <= 0.25
    assert len(report["per_view_left_px"]) == 25 and len(report["per_pair"]) == 25


def test_rectified_vertical_error(report: dict) -> None:
    assert report["rectified_vertical_error_mean_px"] <= 0.25
    assert report["rectified_vertical_error_max_px"] < 1.5


def test_agrees_with_owner_extrinsics(chess_run: Path, chess_dir: Path) -> None:
    fs = cv2.FileStorage(str(chess_dir / "extrinsics.yml"), cv2.FILE_STORAGE_READ)
    R_ref, T_ref = fs.getNode("R").mat(), fs.getNode("T").mat().ravel()
    fs.release()
    calib = read_calib_yaml(chess_run / "calib.yaml")
    assert _angle_deg(calib.R @ R_ref.T) < 0.5
    assert _vec_angle_deg(calib.T, T_ref) < 1.0
    # Intrinsics agree with the owner's too (they used another distortion model and one shared focal length).
    fs = cv2.FileStorage(str(chess_dir / "intrinsics.yml"), cv2.FILE_STORAGE_READ)
    for K, key in ((calib.K1, "M1"), (calib.K2, "M2")):
        K_ref = fs.getNode(key).mat()
        assert K[0, 0] == pytest.approx(K_ref[0, 0], rel=0.01) and K[1, 1] == pytest.approx(K_ref[1, 1], rel=0.01)
        assert np.abs(K[:2, 2] - K_ref[:2, 2]).max() < 3.0
    fs.release()
    # The owner's T is in its own board units; with 23.9 mm squares |T| comes out near the 92 mm it implies.
    assert abs(calib.baseline_m - np.linalg.norm(T_ref) * SQUARE_M / 23.9) < 0.002


def test_baseline_scales_with_square(chess_detections, chess_run: Path) -> None:
    base = read_calib_yaml(chess_run / "calib.yaml")
    det = chess_detections
    result = calibrate_stereo(Board(9, 6, 0.05), det.left, det.right, det.image_size)
    assert result.calibration.baseline_m / base.baseline_m == pytest.approx(0.05 / SQUARE_M, rel=1e-4)
    np.testing.assert_allclose(result.calibration.K1, base.K1, rtol=1e-4)
    assert result.calibration.rms_px == pytest.approx(base.rms_px, abs=1e-3)


def test_calib_yaml_contract(chess_run: Path) -> None:
    doc = yaml.safe_load((chess_run / "calib.yaml").read_text())
    assert doc["image_size"] == [640, 512]
    for side in ("left", "right"):
        assert np.array(doc[side]["K"]).shape == (3, 3) and len(doc[side]["D"]) == 5
    assert np.array(doc["R"]).shape == (3, 3) and len(doc["T"]) == 3
    shapes = {"R1": (3, 3), "R2": (3, 3), "P1": (3, 4), "P2": (3, 4), "Q": (4, 4)}
    assert {k: np.array(v).shape for k, v in doc["rectification"].items()} == shapes
    assert isinstance(doc["rms_px"], float)
    # The stored rectification is what cv2.stereoRectify gives for the stored K, D, R, T.
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        np.array(doc["left"]["K"]), np.array(doc["left"]["D"]), np.array(doc["right"]["K"]),
        np.array(doc["right"]["D"]), (640, 512), np.array(doc["R"]), np.array(doc["T"]).reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    np.testing.assert_allclose(np.array(doc["rectification"]["P2"]), P2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.array(doc["rectification"]["R1"]), R1, atol=1e-12)
    # calib.txt: rectified P0 / P1, P1[0,3] = -fx * (signed) baseline.
    P = read_kitti_calib_txt(chess_run / "calib.txt")
    calib = read_calib_yaml(chess_run / "calib.yaml")
    np.testing.assert_allclose(P["P0"], calib.P1, rtol=1e-10)
    assert P["P1"][0, 3] == pytest.approx(-calib.P1[0, 0] * calib.rectified_baseline_m, rel=1e-10)
    assert abs(calib.rectified_baseline_m) == pytest.approx(calib.baseline_m, rel=1e-9)


def test_report_outputs(chess_run: Path, report: dict) -> None:
    for key in ("pairs_used", "pairs_detected", "rms_px", "rms_left_px", "rms_right_px", "baseline_m",
                "rectified_vertical_error_mean_px", "rectified_vertical_error_max_px", "outliers", "outlier_rule"):
        assert key in report
    # The right camera of this rig sits to the left of the left one (as in the owner's result: T_x > 0).
    assert report["rectified_baseline_m"] < 0 and any("swap" in w for w in report["warnings"])
    flagged = {p["pair"] for p in report["per_pair"] if p["outlier"]}
    assert flagged == set(report["outliers"]["stereo"])
    errs = np.array([p["stereo_px"] for p in report["per_pair"]])
    assert all(e > outlier_threshold(errs) - 1e-4 for e in errs[[p["outlier"] for p in report["per_pair"]]])
    img = cv2.imread(str(chess_run / "rectified_pair.png"))
    assert img is not None and img.shape == (512, 1280, 3)
    # Every view records its chosen refinement, whose residual is the smallest of its cornerSubPix / saddle-fit
    # candidates.
    for side in ("left", "right"):
        per_view = report["views"][side]["per_view"]
        assert len(per_view) == 25
        for v in per_view.values():
            windows = {k: f for k, f in v["candidates_fit_rms_px"].items() if k.startswith("w")}
            assert v["method"] in ("cornerSubPix", "saddle_fit", "findChessboardCornersSB")
            if v["method"] == "cornerSubPix":
                assert v["fit_rms_px"] == min(windows.values()) and f"w{v['half_window_px']}" in windows
            if v["method"] == "saddle_fit":
                assert v["fit_rms_px"] == v["candidates_fit_rms_px"]["saddle"] <= min(windows.values())
            assert 0 <= v["tilt_deg"] < 80 and v["fit_rms_px"] < 0.3
        assert 0.3 < report["views"][side]["image_coverage"] <= 1.0
        assert report["views"][side]["badly_refined"] == []


def test_rectified_vertical_error_is_measured(chess_detections) -> None:
    """The error check catches a wrong rectification: rotating R by 0.3 deg about the baseline raises it."""
    det = chess_detections
    result = calibrate_stereo(Board(9, 6, SQUARE_M), det.left, det.right, det.image_size)
    calib = result.calibration
    i = result.used[0]
    good = np.abs(rectified_vertical_errors(calib, det.left[i].corners, det.right[i].corners)).mean()
    R2_bad = cv2.Rodrigues(np.array([np.radians(0.3), 0.0, 0.0]))[0] @ calib.R2
    calib.R2 = R2_bad
    bad = np.abs(rectified_vertical_errors(calib, det.left[i].corners, det.right[i].corners)).mean()
    assert good < 0.25 and bad > 2.0


def test_drop_worst_and_refine(chess_detections) -> None:
    det = chess_detections
    board = Board(9, 6, SQUARE_M)
    base = calibrate_stereo(board, det.left, det.right, det.image_size)
    worst = np.argsort(-np.sqrt((base.per_view_stereo_px**2).mean(axis=1)))[:2]
    dropped = calibrate_stereo(board, det.left, det.right, det.image_size, drop_worst=2)
    assert dropped.dropped == sorted(base.used[k] for k in worst)
    assert len(dropped.used) == 23 and dropped.calibration.rms_px < base.calibration.rms_px
    refined = calibrate_stereo(board, det.left, det.right, det.image_size, refine_intrinsics=True)
    # More free parameters from the same start can only lower the stereo error.
    assert refined.calibration.rms_px <= base.calibration.rms_px + 1e-6
    assert _angle_deg(refined.calibration.R @ base.calibration.R.T) < 0.5


def test_corner_order_flip_is_undone(chess_detections) -> None:
    """A right detection listed in the opposite corner order (a 180-degree ambiguity) gives the same calibration."""
    det = chess_detections
    board = Board(9, 6, SQUARE_M)
    base = calibrate_stereo(board, det.left, det.right, det.image_size)
    flipped = [Detection(d.corners[::-1].copy(), d.ids) if k % 3 == 0 else d for k, d in enumerate(det.right)]
    again = calibrate_stereo(board, det.left, flipped, det.image_size)
    np.testing.assert_allclose(again.calibration.T, base.calibration.T, atol=1e-6)
    assert again.calibration.rms_px == pytest.approx(base.calibration.rms_px, rel=1e-5)


def test_folder_loader_reads_calib_yaml(chess_detections, chess_dir: Path, tmp_path: Path) -> None:
    """End to end: calibrate (cameras swapped so the baseline is positive), load with the folder loader, and the
    loader's rectified images show the board on the same rows in both images."""
    folder = pytest.importorskip("vslam.datasets.folder")
    det = chess_detections
    result = calibrate_stereo(Board(9, 6, SQUARE_M), det.right, det.left, det.image_size)
    calib = result.calibration
    assert calib.rectified_baseline_m > 0
    seq_dir = tmp_path / "seq"
    (seq_dir / "left").mkdir(parents=True)
    (seq_dir / "right").mkdir()
    for k, (lp, rp) in enumerate(det.pairs[:3]):
        (seq_dir / "left" / f"{k:06d}.jpg").symlink_to(rp)  # swapped: the right files are the left camera
        (seq_dir / "right" / f"{k:06d}.jpg").symlink_to(lp)
    write_calib_yaml(seq_dir / "calib.yaml", calib)
    seq = folder.StereoFolder(seq_dir)
    assert len(seq) == 3
    assert seq.camera.baseline == pytest.approx(calib.baseline_m, rel=1e-9)
    assert seq.camera.fx == pytest.approx(calib.P1[0, 0], rel=1e-9)
    frame = seq[0]
    board = Board(9, 6, SQUARE_M)
    a, b = detect_board(frame.left, board), detect_board(frame.right, board)
    assert a is not None and b is not None
    # Bilinear remap blurs the corners slightly; rows must still agree to well under a pixel.
    assert np.abs(a.corners[:, 1] - b.corners[:, 1]).mean() < 0.35


def _render_view(board_img: np.ndarray, board_to_px: np.ndarray, K: np.ndarray, R_cb: np.ndarray, t_cb: np.ndarray,
                 size: tuple[int, int]) -> np.ndarray:
    """Grey image of the flat board seen by a pinhole camera (no distortion) with board pose R_cb, t_cb (metres)."""
    # Render 4x larger and average down: a plain warp would alias the square edges and jitter the corners.
    f = 4
    up = np.array([[f, 0, (f - 1) / 2], [0, f, (f - 1) / 2], [0, 0, 1.0]])  # pixel centres of the big image
    H = up @ K @ np.column_stack([R_cb[:, 0], R_cb[:, 1], t_cb]) @ np.linalg.inv(board_to_px)
    big = cv2.warpPerspective(board_img, H, (size[0] * f, size[1] * f), flags=cv2.INTER_LINEAR, borderValue=255)
    return cv2.resize(big, size, interpolation=cv2.INTER_AREA)


def _synthetic_charuco_rig(out: Path, n_views: int = 20, seed: int = 0):
    """Render a ChArUco board (7x5, 40 mm squares) seen by a known stereo rig into out/left, out/right."""
    board = Board(7, 5, 0.04, charuco=True, marker_m=0.03, dictionary="DICT_4X4_50")
    pps, margin = 80, 40  # board image pixels per square, white margin in pixels
    img = board.charuco_board().generateImage((7 * pps + 2 * margin, 5 * pps + 2 * margin), marginSize=margin)
    s = pps / board.square_m
    # Board metres -> board-image pixel centres (OpenCV's pixel centres sit at integer coordinates).
    board_to_px = np.array([[s, 0, margin - 0.5], [0, s, margin - 0.5], [0, 0, 1.0]])
    size = (640, 480)
    K = np.array([[520.0, 0, 322.0], [0, 518.0, 236.0], [0, 0, 1]])
    R_lr = cv2.Rodrigues(np.radians([0.4, -1.2, 0.3]))[0]
    T_lr = np.array([-0.12, 0.002, 0.003])
    rng = np.random.default_rng(seed)
    (out / "left").mkdir(parents=True)
    (out / "right").mkdir()
    centre = np.array([0.14, 0.10, 0.0])
    for k in range(n_views):
        tilt = np.radians(rng.uniform(-30, 30, 3) * np.array([1, 1, 0.5]))
        R_cb = cv2.Rodrigues(tilt)[0]
        target = np.array([rng.uniform(-0.06, 0.18), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.7)])
        t_cb = target - R_cb @ centre
        for side, (R, t) in (("left", (R_cb, t_cb)), ("right", (R_lr @ R_cb, R_lr @ t_cb + T_lr))):
            cv2.imwrite(str(out / side / f"{k:03d}.png"), _render_view(img, board_to_px, K, R, t, size))
    return board, K, R_lr, T_lr


@pytest.fixture(scope="module")
def charuco_rig(tmp_path_factory: pytest.TempPathFactory):
    """Rendered ChArUco views of a known rig: (image folder, board, K, R, T)."""
    img = tmp_path_factory.mktemp("charuco") / "img"
    return (img, *_synthetic_charuco_rig(img))


def test_synthetic_charuco_rig(charuco_rig, tmp_path: Path) -> None:
    """Against the known rig: T to 1.5 mm, rotation to 0.2 deg, focal length to 0.5 % (20 views, 0.07 px noise)."""
    img, board, K, R_lr, T_lr = charuco_rig
    rc = cli_main(["calibrate", "--left", str(img / "left"), "--right", str(img / "right"),
                   "--charuco", "--board", "7x5", "--square", "0.04", "--marker", "0.03", "--dictionary",
                   "DICT_4X4_50", "--quiet", "-o", str(tmp_path / "out")])
    assert rc == 0
    calib = read_calib_yaml(tmp_path / "out" / "calib.yaml")
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["pairs_used"] == 20
    assert np.linalg.norm(calib.T - T_lr) < 1.5e-3
    assert _angle_deg(calib.R @ R_lr.T) < 0.2
    assert calib.K1[0, 0] == pytest.approx(K[0, 0], rel=5e-3)
    assert calib.rectified_baseline_m > 0
    # Its boards stay within the middle of the image (44 % of it), which the coverage check reports; nothing else.
    assert all("cover only" in w for w in rep["warnings"])
    assert all(rep["views"][s]["image_coverage"] < 0.5 for s in ("left", "right")) == (len(rep["warnings"]) == 2)
    assert rep["rectified_vertical_error_mean_px"] < 0.25


# ---------------------------------------------------------------- errors a user can cause

def _run(*argv: str) -> None:
    """Run `vslam calibrate` through the library path so VslamError propagates."""
    from vslam.cli.calibrate import add_parser, main
    import argparse

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    add_parser(sub)
    main(parser.parse_args(["calibrate", *argv]))


def test_error_no_images(tmp_path: Path) -> None:
    with pytest.raises(VslamError, match="no images match"):
        _run("--left", str(tmp_path / "left*.png"), "--right", str(tmp_path / "right*.png"), "--board", "9x6",
             "--square", "0.02", "-o", str(tmp_path / "out"))


def test_error_counts_differ(tmp_path: Path) -> None:
    for name in ("left1.png", "left2.png", "right1.png"):
        cv2.imwrite(str(tmp_path / name), np.full((48, 64), 128, np.uint8))
    # --left as the file list an unquoted glob expands to, --right as a quoted glob.
    with pytest.raises(VslamError, match="--left matches 2 images .* --right matches 1"):
        _run("--left", str(tmp_path / "left1.png"), str(tmp_path / "left2.png"), "--right",
             str(tmp_path / "right*.png"), "--board", "9x6",
             "--square", "0.02", "-o", str(tmp_path / "out"))


def test_error_sizes_differ(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "left1.png"), np.full((48, 64), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "right1.png"), np.full((50, 64), 128, np.uint8))
    with pytest.raises(VslamError, match=r"right1\.png is 64x50 but .*left1\.png is 64x48"):
        _run("--left", str(tmp_path / "left*.png"), "--right", str(tmp_path / "right*.png"), "--board", "9x6",
             "--square", "0.02", "-o", str(tmp_path / "out"))


def test_error_too_few_boards_names_images(tmp_path: Path, chess_dir: Path) -> None:
    # Two real pairs and four pairs without a board: too few, and the message names the failing images.
    for k in range(6):
        for side in ("left", "right"):
            if k < 2:
                img = cv2.imread(str(chess_dir / f"{side}0{k + 1}.jpg"), cv2.IMREAD_GRAYSCALE)
            else:
                img = np.full((512, 640), 90 + 10 * k, np.uint8)
            cv2.imwrite(str(tmp_path / f"{side}{k}.png"), img)
    with pytest.raises(VslamError, match=r"only 2 of 6 pairs.*not found in: left2\.png, right2\.png, left3\.png"):
        _run("--left", str(tmp_path / "left*"), "--right", str(tmp_path / "right*"), "--board", "9x6",
             "--square", "0.02", "--quiet", "-o", str(tmp_path / "out"))


def test_error_wrong_board_size_suggests_detected(chess_dir: Path, tmp_path: Path) -> None:
    # The user counted squares (10x7) instead of inner corners (9x6).
    with pytest.raises(VslamError, match=r"use --board 9x6"):
        _run("--left", str(chess_dir / "left0[2-4].jpg"), "--right", str(chess_dir / "right0[2-4].jpg"),
             "--board", "10x7", "--square", "0.02", "--quiet", "-o", str(tmp_path / "out"))


def test_error_charuco_suggests_size_and_dictionary(charuco_rig, tmp_path: Path) -> None:
    img = charuco_rig[0]
    common = ["--left", str(img / "left"), "--right", str(img / "right"), "--charuco", "--square", "0.04",
              "--marker", "0.03", "--quiet", "-o", str(tmp_path / "out")]
    with pytest.raises(VslamError, match=r"use --board 7x5"):
        _run(*common, "--board", "5x7")
    with pytest.raises(VslamError, match=r"use --dictionary DICT_4X4_50"):
        _run(*common, "--board", "7x5", "--dictionary", "DICT_5X5_50")


def test_error_bad_arguments() -> None:
    with pytest.raises(VslamError, match="COLSxROWS"):
        parse_board_size("nine by six")
    with pytest.raises(VslamError, match="marker"):
        Board(7, 5, 0.04, charuco=True)
    with pytest.raises(VslamError, match="dictionary"):
        Board(7, 5, 0.04, charuco=True, marker_m=0.03, dictionary="DICT_9X9_1")
    with pytest.raises(VslamError, match="positive"):
        Board(9, 6, 0.0)


# ---------------------------------------------------------------- calib.yaml reader and writer

KITTI_YAML = ROOT / "calib" / "kitti_2011_09_26.yaml"


def _write_doc(path: Path, doc: dict) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_calib_yaml_round_trip_is_byte_identical(tmp_path: Path) -> None:
    """Reading and writing back a calib.yaml reproduces the file, header comment, key order and extras included."""
    calib = read_calib_yaml(KITTI_YAML)
    assert "source" in calib.extra and calib.Q is not None
    out = write_calib_yaml(tmp_path / "calib.yaml", calib)
    assert out.read_bytes() == KITTI_YAML.read_bytes()


def test_calib_yaml_without_rectification_is_computed(tmp_path: Path) -> None:
    """No `rectification` entry: R1, R2, P1, P2, Q are those of cv2.stereoRectify(alpha=0, zero disparity)."""
    doc = yaml.safe_load(KITTI_YAML.read_text())
    del doc["rectification"]
    doc["rms_px"] = 0.3
    calib = read_calib_yaml(_write_doc(tmp_path / "c.yaml", doc))
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        np.array(doc["left"]["K"]), np.array(doc["left"]["D"]), np.array(doc["right"]["K"]),
        np.array(doc["right"]["D"]), tuple(doc["image_size"]), np.array(doc["R"]), np.array(doc["T"]).reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    for got, ref in ((calib.R1, R1), (calib.R2, R2), (calib.P1, P1), (calib.P2, P2), (calib.Q, Q)):
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    assert calib.rms_px == 0.3


def test_calib_yaml_rectification_without_q(tmp_path: Path) -> None:
    """A rectification entry without Q (the folder loader's format allows it) reads, and is written back without Q."""
    doc = yaml.safe_load(KITTI_YAML.read_text())
    del doc["rectification"]["Q"]
    doc.pop("rms_px")
    calib = read_calib_yaml(_write_doc(tmp_path / "c.yaml", doc))
    assert calib.Q is None and np.isnan(calib.rms_px)
    np.testing.assert_array_equal(calib.P2, np.array(doc["rectification"]["P2"]))
    again = yaml.safe_load(write_calib_yaml(tmp_path / "d.yaml", calib).read_text())
    assert set(again["rectification"]) == {"R1", "R2", "P1", "P2"}


def _broken(doc: dict, case: str) -> dict:
    """A copy of `doc` with one user error in it."""
    doc = yaml.safe_load(yaml.safe_dump(doc))
    if case == "missing_R":
        del doc["R"]
    elif case == "left_not_mapping":
        doc["left"] = [1, 2, 3]
    elif case == "K_shape":
        doc["left"]["K"] = [[1, 0, 2], [0, 1, 2]]
    elif case == "T_text":
        doc["T"] = ["a", "b", "c"]
    elif case == "nan":
        doc["right"]["K"][0][0] = float("nan")
    elif case == "det":
        doc["R"] = (2 * np.eye(3)).tolist()
    elif case == "distortion":
        doc["right"]["D"] = [0.1, 0.2, 0.0]
    elif case == "rect_incomplete":
        del doc["rectification"]["P2"]
    elif case == "rect_shape":
        doc["rectification"]["P1"] = np.eye(3).tolist()
    elif case == "image_size":
        doc["image_size"] = [1392.5, 512]
    return doc


@pytest.mark.parametrize("case, message", [
    ("missing_R", r"no 'R' entry; calib.yaml needs image_size"),
    ("left_not_mapping", r"'left' must be a mapping with K"),
    ("K_shape", r"'left.K' must be 3 x 3 finite numbers"),
    ("T_text", r"'T' must be 3 finite numbers"),
    ("nan", r"'right.K' must be 3 x 3 finite numbers"),
    ("det", r"'R' is not a rotation matrix \(det 8.0000"),
    ("distortion", r"'right.D' has 3 coefficients"),
    ("rect_incomplete", r"'rectification' needs R1, R2 \(3x3\) and P1, P2"),
    ("rect_shape", r"'rectification.P1' must be 3 x 4"),
    ("image_size", r"'image_size' must be \[width, height\] in whole pixels"),
])
def test_calib_yaml_errors_name_file_and_key(tmp_path: Path, case: str, message: str) -> None:
    path = _write_doc(tmp_path / "calib.yaml", _broken(yaml.safe_load(KITTI_YAML.read_text()), case))
    with pytest.raises(VslamError, match=message) as e:
        read_calib_yaml(path)
    assert str(e.value).startswith(str(path))


def test_calib_yaml_missing_file_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(VslamError, match="calibration file not found; run `vslam calibrate"):
        read_calib_yaml(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_size: [1, 2\nleft: {K: \n")
    with pytest.raises(VslamError, match="not valid YAML") as e:
        read_calib_yaml(bad)
    assert str(bad) in str(e.value)
    bad.write_text("- just\n- a list\n")
    with pytest.raises(VslamError, match="expected a YAML mapping"):
        read_calib_yaml(bad)


def test_kitti_cam_to_cam_missing_row_names_file(tmp_path: Path) -> None:
    src = data_path("kitti_raw_unrect", "2011_09_26", "calib_cam_to_cam.txt")
    broken = tmp_path / "calib_cam_to_cam.txt"
    broken.write_text("".join(l + "\n" for l in src.read_text().splitlines() if not l.startswith("D_01:")))
    with pytest.raises(VslamError, match=r"row 'D_01:' is missing, expected 5 numbers") as e:
        read_kitti_cam_to_cam(broken)
    assert str(broken) in str(e.value)
    with pytest.raises(VslamError, match="file not found"):
        read_kitti_cam_to_cam(tmp_path / "nope.txt")


# ---------------------------------------------------------------- example calibration files in calib/

def test_kitti_example_matches_kitti_rectification() -> None:
    """calib/kitti_2011_09_26.yaml reproduces KITTI's own rectifying rotations and baseline."""
    cam_to_cam = data_path("kitti_raw_unrect", "2011_09_26", "calib_cam_to_cam.txt")
    shipped = read_calib_yaml(ROOT / "calib" / "kitti_2011_09_26.yaml")
    fresh = read_kitti_cam_to_cam(cam_to_cam)
    np.testing.assert_allclose(shipped.P2, fresh.P2, rtol=1e-9)
    kitti = {}
    for line in cam_to_cam.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.startswith(("R_rect_", "P_rect_")):
            kitti[key] = np.array(rest.split(), float)
    # KITTI rectified with the same construction: R1, R2 equal R_rect_00, R_rect_01 to their printed digits.
    np.testing.assert_allclose(shipped.R1, kitti["R_rect_00"].reshape(3, 3), atol=2e-6)
    np.testing.assert_allclose(shipped.R2, kitti["R_rect_01"].reshape(3, 3), atol=2e-6)
    P_rect_01 = kitti["P_rect_01"].reshape(3, 4)
    assert shipped.rectified_baseline_m == pytest.approx(-P_rect_01[0, 3] / P_rect_01[0, 0], abs=5e-4)


def test_kitti_example_rectifies_raw_images() -> None:
    """Rectifying a raw KITTI pair with the example file puts ORB matches on the same rows (sub-pixel)."""
    seq = data_path("kitti_raw_unrect", "2011_09_26", "2011_09_26_drive_unknown_extract")
    calib = read_calib_yaml(ROOT / "calib" / "kitti_2011_09_26.yaml")
    rect = []
    for cam, K, D, Rr, P in (("image_00", calib.K1, calib.D1, calib.R1, calib.P1),
                             ("image_01", calib.K2, calib.D2, calib.R2, calib.P2)):
        img = cv2.imread(str(sorted((seq / cam / "data").glob("*.png"))[0]), cv2.IMREAD_GRAYSCALE)
        mx, my = cv2.initUndistortRectifyMap(K, D, Rr, P, calib.image_size, cv2.CV_32FC1)
        rect.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR))
    orb = cv2.ORB_create(3000)
    (ka, da), (kb, db) = (orb.detectAndCompute(r, None) for r in rect)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    a = np.array([ka[m.queryIdx].pt for m in matches])
    b = np.array([kb[m.trainIdx].pt for m in matches])
    dy = a[:, 1] - b[:, 1]
    good = (np.abs(dy) < 3) & (a[:, 0] - b[:, 0] > 0)
    assert good.sum() > 200
    assert abs(np.median(dy[good])) < 0.3


def test_make_board_images_are_detected(tmp_path: Path) -> None:
    """calib/make_board.py boards are found by the detector at the size they were made for."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_board", ROOT / "calib" / "make_board.py")
    mb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mb)
    assert mb.main(["chessboard", "--board", "8x5", "--square", "0.02", "--dpi", "50", "-o",
                    str(tmp_path / "c.png")]) == 0
    chess = Board(8, 5, 0.02)
    img = cv2.imread(str(tmp_path / "c.png"), cv2.IMREAD_GRAYSCALE)
    det = detect_board(img, chess)
    assert det is not None and len(det) == 40
    # Inner corners sit on the square grid of the image: one square = round(0.02 m at 50 dpi) = 39 px.
    assert np.diff(np.sort(np.unique(np.round(det.corners[:, 0]))))[0] == pytest.approx(39, abs=1)
    charuco = Board(5, 7, 0.03, charuco=True, marker_m=0.022, dictionary="DICT_5X5_50")
    img = mb.board_image(charuco, 60)
    det = detect_board(img, charuco)
    assert det is not None and len(det) == 24
