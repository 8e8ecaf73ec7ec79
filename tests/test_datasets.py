"""Dataset loaders on the reference data: counts, cameras, ground truth, rectification quality, user errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import data_path
from vslam.datasets import detect_dataset_format, open_sequence
from vslam.datasets.base import DamagedFrame, read_grey
from vslam.errors import VslamError
from vslam.trajectory import read_tum

# ----------------------------------------------------------------------------------------------------------------
# Rectification check: ORB + cross-checked brute-force matching between left and right of a few frames.


def orb_vertical_offsets(pairs: list[tuple[np.ndarray, np.ndarray]], max_hamming: int = 30, max_disp: float = 100.0):
    """(|dy| of all plausible matches, inlier mask of a RANSAC fundamental-matrix fit) over the given image pairs.

    Plausible: Hamming distance < max_hamming and 0 < disparity < max_disp px. The fundamental matrix is a general
    two-view model (it does not presume rectification), so its inliers reject false matches on repeated texture
    while any rectification error stays in their dy.
    """
    orb = cv2.ORB_create(2000)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    dys, inliers = [], []
    for left, right in pairs:
        k1, d1 = orb.detectAndCompute(left, None)
        k2, d2 = orb.detectAndCompute(right, None)
        m = [x for x in bf.match(d1, d2) if x.distance < max_hamming]
        p1 = np.float64([k1[x.queryIdx].pt for x in m])
        p2 = np.float64([k2[x.trainIdx].pt for x in m])
        disp = p1[:, 0] - p2[:, 0]
        ok = (disp > 0) & (disp < max_disp)
        p1, p2 = p1[ok], p2[ok]
        _F, mask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, 1.0, 0.999)
        dys.append(np.abs(p1[:, 1] - p2[:, 1]))
        inliers.append(mask.ravel().astype(bool))
    return np.concatenate(dys), np.concatenate(inliers)


def rectified_pairs(seq, n: int = 3):
    idx = np.linspace(0, len(seq) - 1, n).round().astype(int)
    return [(f.left, f.right) for f in (seq[int(i)] for i in idx)]


def raw_pairs(seq, n: int = 3):
    idx = np.linspace(0, len(seq) - 1, n).round().astype(int)
    return [(read_grey(seq._left[i]), read_grey(seq._right[i])) for i in idx]


def print_dy(name: str, dy: np.ndarray, inl: np.ndarray) -> None:
    print(f"{name}: {len(dy)} matches, mean |dy| all {dy.mean():.3f} px, "
          f"{inl.mean():.1%} F-inliers with mean |dy| {dy[inl].mean():.3f} px")


# ----------------------------------------------------------------------------------------------------------------
# KITTI odometry


def kitti_odometry_seq():
    return data_path("kitti_odometry", "sequences", "S2")


def test_kitti_odometry_counts_camera_and_ground_truth():
    path = kitti_odometry_seq()
    seq = open_sequence(path)
    assert seq.format == "kitti_odometry"
    assert len(seq) == 51
    assert seq.camera.fx == pytest.approx(718.856, abs=1e-9)
    assert seq.camera.baseline == pytest.approx(386.1448 / 718.856, rel=1e-12)
    assert seq.camera.baseline == pytest.approx(0.53716, abs=1e-5)
    assert (seq.camera.width, seq.camera.height) == (1241, 376)
    gt_file = path.parent.parent / "poses" / "S2.txt"
    expected = np.loadtxt(gt_file).reshape(-1, 3, 4)
    assert seq.ground_truth is not None and len(seq.ground_truth) == 51
    np.testing.assert_array_equal(seq.ground_truth_frames, np.arange(51))
    np.testing.assert_array_equal(seq.ground_truth.poses[:, :3, :], expected)
    np.testing.assert_array_equal(seq.ground_truth.timestamps, seq.timestamps())
    np.testing.assert_allclose(seq.timestamps(), np.loadtxt(path / "times.txt"))


def test_kitti_odometry_frames_are_the_files_and_root_path_works():
    path = kitti_odometry_seq()
    seq = open_sequence(path.parent.parent)  # the root with a single sequence
    assert len(seq) == 51
    f = seq[-1]
    assert f.index == 50 and f.left.dtype == np.uint8 and f.left.shape == (376, 1241)
    np.testing.assert_array_equal(f.left, cv2.imread(str(path / "image_0" / "000050.png"), cv2.IMREAD_GRAYSCALE))
    np.testing.assert_array_equal(f.right, cv2.imread(str(path / "image_1" / "000050.png"), cv2.IMREAD_GRAYSCALE))
    assert [fr.index for fr in seq][:3] == [0, 1, 2]


def write_kitti_odometry(root: Path, n_left: int = 3, n_right: int = 3, colour: bool = False,
                         calib_rows: dict | None = None, times: int | None = None) -> Path:
    """A tiny fake KITTI odometry sequence root/sequences/00 (64x48 images); returns the sequence folder."""
    seq = root / "sequences" / "00"
    names = ("image_2", "image_3") if colour else ("image_0", "image_1")
    rng = np.random.default_rng(0)
    for name, n in zip(names, (n_left, n_right)):
        (seq / name).mkdir(parents=True)
        for i in range(n):
            shape = (48, 64, 3) if colour else (48, 64)
            cv2.imwrite(str(seq / name / f"{i:06d}.png"), rng.integers(0, 255, shape, dtype=np.uint8))
    rows = {
        "P0": [50, 0, 32, 0, 0, 50, 24, 0, 0, 0, 1, 0],
        "P1": [50, 0, 32, -25, 0, 50, 24, 0, 0, 0, 1, 0],
        "P2": [50, 0, 32, 3, 0, 50, 24, 0.5, 0, 0, 1, 0.01],
        "P3": [50, 0, 32, -22, 0, 50, 24, 0.5, 0, 0, 1, 0.01],
    }
    if calib_rows is not None:
        rows = calib_rows
    (seq / "calib.txt").write_text("".join(f"{k}: {' '.join(map(str, v))}\n" for k, v in rows.items()))
    if times is not None:
        (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(times)))
    return seq


def test_kitti_odometry_colour_pair_is_grey_and_ground_truth_follows_cam2(tmp_path):
    seq_dir = write_kitti_odometry(tmp_path, colour=True, times=3)
    rng = np.random.default_rng(1)
    from vslam.geometry.se3 import make_pose
    from vslam.geometry.so3 import so3_exp

    poses = make_pose(so3_exp(rng.normal(0, 0.2, (3, 3))), rng.normal(0, 1, (3, 3)))
    poses[0] = np.eye(4)
    (tmp_path / "poses").mkdir()
    np.savetxt(tmp_path / "poses" / "00.txt", poses[:, :3, :].reshape(3, 12), fmt="%.17g")
    seq = open_sequence(seq_dir)
    assert len(seq) == 3 and not seq.timestamps_nominal
    img = cv2.imread(str(seq_dir / "image_2" / "000001.png"))
    np.testing.assert_array_equal(seq[1].left, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    # P2, P3 share K = [[50,0,32],[0,50,24],[0,0,1]]: baseline (3 - -22) / 50 = 0.5 m.
    assert seq.camera.baseline == pytest.approx(0.5, rel=1e-12)
    # cam2 centre in cam0 coordinates: c = -K^-1 P2[:,3]; its world position at frame k is T_w_c0[k] c, and the
    # world of cam2 starts at c (same orientation, the images are rectified).
    K = np.array([[50, 0, 32], [0, 50, 24], [0, 0, 1.0]])
    c = -np.linalg.solve(K, np.array([3, 0.5, 0.01]))
    expected = poses[:, :3, :3] @ c + poses[:, :3, 3] - c
    np.testing.assert_allclose(seq.ground_truth.positions, expected, atol=1e-12)
    np.testing.assert_allclose(seq.ground_truth.poses[0], np.eye(4), atol=1e-15)


def test_kitti_odometry_without_times_is_nominal_10hz(tmp_path):
    seq = open_sequence(write_kitti_odometry(tmp_path))
    assert seq.timestamps_nominal
    np.testing.assert_allclose(seq.timestamps(), [0.0, 0.1, 0.2])
    assert seq.ground_truth is None


# ----------------------------------------------------------------------------------------------------------------
# KITTI raw


def test_kitti_raw_sync_counts_camera_timestamps_and_gt():
    drive = data_path("kitti_raw", "2011_09_26", "2011_09_26_drive_0001_sync")
    gt = data_path("kitti_raw", "ground_truth", "2011_09_26_drive_0001_sync.txt")
    seq = open_sequence(drive)
    assert seq.format == "kitti_raw" and not seq.rectified_on_load
    assert len(seq) == 108
    assert seq.camera.fx == pytest.approx(721.5377, abs=1e-9)
    assert seq.camera.baseline == pytest.approx(387.5744 / 721.5377, rel=1e-12)
    assert (seq.camera.width, seq.camera.height) == (1242, 375)
    assert seq.ground_truth is None  # KITTI raw has no poses file of its own
    t = seq.timestamps()
    # 13:02:25.967790592 -> 13:02:26.070920448 (first two lines of image_00/timestamps.txt), exact in ns
    assert t[0] == 0.0 and t[1] == pytest.approx(0.103129856, abs=1e-12)
    assert np.all(np.diff(t) > 0)
    seq = open_sequence(drive, gt=gt)
    assert len(seq.ground_truth) == 108
    np.testing.assert_array_equal(seq.ground_truth_frames, np.arange(108))
    np.testing.assert_array_equal(seq.ground_truth.poses[:, :3, :], np.loadtxt(gt).reshape(-1, 3, 4))
    f = seq[107]
    assert f.left.shape == (375, 1242) and f.right.dtype == np.uint8


def test_kitti_raw_extract_is_rectified_on_load():
    drive = data_path("kitti_raw_unrect", "2011_09_26", "2011_09_26_drive_unknown_extract")
    seq = open_sequence(drive)
    assert seq.format == "kitti_raw" and seq.rectified_on_load and len(seq) == 20
    assert seq.camera.fx == pytest.approx(721.5377, abs=1e-9)
    assert seq.camera.baseline == pytest.approx(387.5744 / 721.5377, rel=1e-12)
    f = seq[0]
    assert f.left.shape == (375, 1242) and f.right.shape == (375, 1242) and f.left.dtype == np.uint8
    dy, inl = orb_vertical_offsets(rectified_pairs(seq))
    print_dy("kitti raw extract, rectified", dy, inl)
    assert inl.sum() > 300 and inl.mean() > 0.5
    assert dy[inl].mean() < 0.5
    # Control: the raw images are far from row-aligned, so the check can fail.
    dy_raw, inl_raw = orb_vertical_offsets(raw_pairs(seq))
    print_dy("kitti raw extract, raw", dy_raw, inl_raw)
    assert dy_raw[inl_raw].mean() > 3.0


# ----------------------------------------------------------------------------------------------------------------
# EuRoC


def euroc_dir():
    return data_path("euroc", "V1_01_easy_micro")


def test_euroc_counts_camera_and_rectification():
    seq = open_sequence(euroc_dir())
    assert seq.format == "euroc" and len(seq) == 95
    assert (seq.camera.width, seq.camera.height) == (752, 480)
    # Rectification keeps the baseline length: |c1 - c0| from the two T_BS.
    T = [np.array(yaml.safe_load((euroc_dir() / "mav0" / c / "sensor.yaml").read_text().split("\n", 1)[1])["T_BS"]["data"])
         .reshape(4, 4) for c in ("cam0", "cam1")]
    assert seq.camera.baseline == pytest.approx(np.linalg.norm(T[1][:3, 3] - T[0][:3, 3]), rel=1e-9)
    stamps = np.loadtxt(euroc_dir() / "mav0" / "cam0" / "data.csv", delimiter=",", dtype=np.int64, usecols=0)
    np.testing.assert_array_equal(seq.timestamps_ns, stamps)
    dy, inl = orb_vertical_offsets(rectified_pairs(seq))
    print_dy("euroc, rectified", dy, inl)
    assert inl.sum() > 300 and inl.mean() > 0.5
    assert dy[inl].mean() < 0.5
    dy_raw, inl_raw = orb_vertical_offsets(raw_pairs(seq))
    print_dy("euroc, raw", dy_raw, inl_raw)
    assert dy_raw[inl_raw].mean() > 3.0


def test_euroc_ground_truth_is_aligned_to_frames():
    gt_file = euroc_dir() / "cam0_groundtruth.tum"
    seq = open_sequence(euroc_dir(), gt=gt_file)
    tum = read_tum(gt_file)
    t = seq.timestamps()
    # Brute force: frames with a ground-truth stamp within 10 ms.
    dt = np.abs(t[:, None] - tum.timestamps[None, :])
    has = dt.min(axis=1) <= 0.01
    assert len(seq.ground_truth) == has.sum() == 74  # the file's 84 poses reach 0.5 s past the clip's last frame
    np.testing.assert_array_equal(seq.ground_truth_frames, np.nonzero(has)[0])
    np.testing.assert_array_equal(seq.ground_truth.timestamps, t[has])
    j = dt[has].argmin(axis=1)
    # Re-expressing cam0 as the rectified left camera is a rotation about the centre: positions unchanged.
    np.testing.assert_allclose(seq.ground_truth.positions, tum.positions[j], atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(seq.ground_truth.rotations, 1, 2) @ tum.rotations[j],
                               np.broadcast_to(seq.R_rect_left, (74, 3, 3)), atol=1e-12)


def test_euroc_csv_ground_truth_is_body_poses(tmp_path):
    """A EuRoC csv holds body poses T_w_B (as the dataset ships them): it must give the same cam0 ground truth."""
    from vslam.geometry.so3 import rotmat_to_quat

    tum_file = euroc_dir() / "cam0_groundtruth.tum"
    ref = open_sequence(euroc_dir(), gt=tum_file)
    tum = read_tum(tum_file)
    T_B_c0 = ref.T_B_c0
    body = tum.poses @ np.linalg.inv(T_B_c0)
    q = rotmat_to_quat(body[:, :3, :3])
    csv = tmp_path / "data.csv"
    with open(csv, "w") as f:
        f.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []\n")
        for t, p, qq in zip(tum.timestamps, body[:, :3, 3], q):
            f.write(f"{round(t * 1e9)},{p[0]:.17g},{p[1]:.17g},{p[2]:.17g},{qq[3]:.17g},{qq[0]:.17g},{qq[1]:.17g},{qq[2]:.17g}\n")
    seq = open_sequence(euroc_dir(), gt=csv)
    np.testing.assert_array_equal(seq.ground_truth_frames, ref.ground_truth_frames)
    np.testing.assert_allclose(seq.ground_truth.poses, ref.ground_truth.poses, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# Folder + calib.yaml


def euroc_calibration() -> dict:
    """The EuRoC clip's calibration written as calib.yaml contents (x_right = R x_left + T)."""
    cams = []
    for c in ("cam0", "cam1"):
        d = yaml.safe_load((euroc_dir() / "mav0" / c / "sensor.yaml").read_text().split("\n", 1)[1])
        fu, fv, cu, cv = d["intrinsics"]
        cams.append(({"K": [[fu, 0, cu], [0, fv, cv], [0, 0, 1]], "D": list(d["distortion_coefficients"]) + [0.0]},
                     np.array(d["T_BS"]["data"]).reshape(4, 4)))
    T_c1_c0 = np.linalg.inv(cams[1][1]) @ cams[0][1]
    return {"image_size": [752, 480], "left": cams[0][0], "right": cams[1][0],
            "R": T_c1_c0[:3, :3].tolist(), "T": T_c1_c0[:3, 3].tolist(), "rms_px": 0.2}


def make_folder(root: Path, left: list[Path], right: list[Path], calib: dict) -> Path:
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    for i, (a, b) in enumerate(zip(left, right)):
        (root / "left" / f"{i:04d}.png").symlink_to(a)
        (root / "right" / f"{i:04d}.png").symlink_to(b)
    (root / "calib.yaml").write_text(yaml.safe_dump(calib))
    return root


def test_folder_matches_euroc_loader(tmp_path):
    ref = open_sequence(euroc_dir())
    folder = make_folder(tmp_path / "f", ref._left[:3], ref._right[:3], euroc_calibration())
    assert detect_dataset_format(folder) == "folder"
    seq = open_sequence(folder)
    assert seq.format == "folder" and len(seq) == 3 and seq.rectified_on_load and seq.timestamps_nominal
    np.testing.assert_allclose(seq.timestamps(), [0.0, 0.1, 0.2])
    for name in ("fx", "fy", "cx", "cy", "baseline"):
        assert getattr(seq.camera, name) == pytest.approx(getattr(ref.camera, name), rel=1e-12)
    np.testing.assert_array_equal(seq[2].left, ref[2].left)
    np.testing.assert_array_equal(seq[2].right, ref[2].right)


def test_folder_uses_given_rectification(tmp_path):
    ref = open_sequence(euroc_dir())
    calib = euroc_calibration()
    c = calib
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        np.array(c["left"]["K"]), np.array(c["left"]["D"]), np.array(c["right"]["K"]), np.array(c["right"]["D"]),
        (752, 480), np.array(c["R"]), np.array(c["T"]).reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    P1[0, 0] = P1[1, 1] = P2[0, 0] = P2[1, 1] = 400.0  # a different (valid) choice, so we see it is used
    P2[0, 3] = -400.0 * 0.11
    calib["rectification"] = {"R1": R1.tolist(), "R2": R2.tolist(), "P1": P1.tolist(), "P2": P2.tolist(), "Q": Q.tolist()}
    seq = open_sequence(make_folder(tmp_path / "f", ref._left[:2], ref._right[:2], calib))
    assert seq.camera.fx == 400.0 and seq.camera.baseline == pytest.approx(0.11, rel=1e-12)
    dy, inl = orb_vertical_offsets(rectified_pairs(seq, 2))
    assert dy[inl].mean() < 0.5


def test_folder_already_rectified_needs_no_remap(tmp_path):
    kitti = kitti_odometry_seq()
    left = sorted((kitti / "image_0").glob("*.png"))[:2]
    right = sorted((kitti / "image_1").glob("*.png"))[:2]
    K = [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]]
    calib = {"image_size": [1241, 376], "left": {"K": K, "D": [0] * 5}, "right": {"K": K, "D": [0] * 5},
             "R": np.eye(3).tolist(), "T": [-0.5371657, 0, 0]}
    folder = make_folder(tmp_path / "f", left, right, calib)
    (folder / "times.txt").write_text("10.0\n10.1\n")
    seq = open_sequence(folder)
    assert not seq.rectified_on_load and not seq.timestamps_nominal
    assert seq.camera.baseline == pytest.approx(0.5371657, rel=1e-12) and seq.camera.cx == 607.1928
    np.testing.assert_array_equal(seq[1].left, cv2.imread(str(left[1]), cv2.IMREAD_GRAYSCALE))
    np.testing.assert_allclose(seq.timestamps(), [10.0, 10.1])


# ----------------------------------------------------------------------------------------------------------------
# Format detection


def test_detection_of_every_format():
    assert detect_dataset_format(kitti_odometry_seq()) == "kitti_odometry"
    assert detect_dataset_format(data_path("kitti_raw", "2011_09_26", "2011_09_26_drive_0001_sync")) == "kitti_raw"
    assert detect_dataset_format(data_path("kitti_raw_unrect", "2011_09_26", "2011_09_26_drive_unknown_extract")) == "kitti_raw"
    assert detect_dataset_format(euroc_dir()) == "euroc"
    assert detect_dataset_format(euroc_dir() / "mav0") == "euroc"


def test_forced_format_is_used():
    with pytest.raises(VslamError, match="left"):
        open_sequence(kitti_odometry_seq(), fmt="folder")
    with pytest.raises(VslamError, match="unknown sequence format"):
        open_sequence(kitti_odometry_seq(), fmt="tartanair")


# ----------------------------------------------------------------------------------------------------------------
# User errors: each names the file at fault and says what to do.


def test_missing_folder(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(VslamError, match="not found") as e:
        open_sequence(missing)
    assert str(missing) in str(e.value)
    with pytest.raises(VslamError, match="not found"):
        open_sequence(missing, fmt="euroc")


def test_left_without_right_is_a_damaged_frame(tmp_path):
    """Images paired by name: a left image whose right one is missing is a frame of its own, skipped when read."""
    seq = write_kitti_odometry(tmp_path, n_left=3, n_right=2)
    s = open_sequence(seq)
    assert len(s) == 3
    s[1]
    with pytest.raises(DamagedFrame, match="other image of this stereo pair is missing") as e:
        s[2]
    assert e.value.reason == "missing partner" and e.value.path == seq / "image_0" / "000002.png"
    (seq / "image_0" / "000001.png").unlink()  # now a right image without its left one
    with pytest.raises(DamagedFrame, match="missing") as e:
        open_sequence(seq)[1]
    assert e.value.path == seq / "image_1" / "000001.png"


def test_left_right_counts_differ_when_names_do_not_pair(tmp_path):
    seq = write_kitti_odometry(tmp_path, n_left=3, n_right=2)
    for i, p in enumerate(sorted((seq / "image_1").glob("*.png"))):
        p.rename(p.with_name(f"right_{i:06d}.png"))
    with pytest.raises(VslamError, match="3 images.*has 2") as e:
        open_sequence(seq)
    assert str(seq / "image_0") in str(e.value) and str(seq / "image_1") in str(e.value)


def test_folder_counts_differ(tmp_path):
    ref = open_sequence(euroc_dir())
    folder = make_folder(tmp_path / "f", ref._left[:3], ref._right[:3], euroc_calibration())
    (folder / "right" / "0002.png").unlink()
    s = open_sequence(folder)
    with pytest.raises(DamagedFrame, match="missing"):
        s[2]
    for p in sorted((folder / "right").glob("*.png")):
        p.rename(p.with_name("r" + p.name))
    with pytest.raises(VslamError, match="one image each per frame"):
        open_sequence(folder)


@pytest.mark.parametrize("content", [b"", b"this is not a png"])
def test_unreadable_or_empty_image(tmp_path, content):
    seq = write_kitti_odometry(tmp_path)
    bad = seq / "image_1" / "000002.png"
    bad.write_bytes(content)
    s = open_sequence(seq)  # the first frame is fine; frames are read lazily
    s[1]
    with pytest.raises(DamagedFrame, match="unreadable or empty") as e:
        s[2]
    assert str(bad) in str(e.value) and e.value.reason == "unreadable"
    first = seq / "image_0" / "000000.png"
    first.write_bytes(content)
    s = open_sequence(seq)  # a damaged first frame is skipped like any other: the size comes from the next one
    with pytest.raises(DamagedFrame, match="unreadable or empty"):
        s[0]
    for p in (seq / "image_0").glob("*.png"):
        p.write_bytes(content)
    with pytest.raises(VslamError, match="unreadable or empty.*none of the first") as e:
        open_sequence(seq)
    assert str(first) in str(e.value)


def test_truncated_and_wrong_size_images(tmp_path):
    seq = write_kitti_odometry(tmp_path)
    png = seq / "image_0" / "000001.png"
    png.write_bytes(png.read_bytes()[:-20])
    cv2.imwrite(str(seq / "image_1" / "000002.png"), np.zeros((40, 64), np.uint8))
    s = open_sequence(seq)
    with pytest.raises(DamagedFrame, match="truncated") as e:
        s[1]
    assert e.value.reason == "truncated" and e.value.path == png
    with pytest.raises(DamagedFrame, match="64x40 but the sequence is 64x48") as e:
        s[2]
    assert e.value.reason == "wrong size"


def test_calib_without_p1(tmp_path):
    seq = write_kitti_odometry(tmp_path, calib_rows={"P0": [50, 0, 32, 0, 0, 50, 24, 0, 0, 0, 1, 0]})
    with pytest.raises(VslamError, match="no 'P1:' row") as e:
        open_sequence(seq)
    assert str(seq / "calib.txt") in str(e.value)


def test_non_positive_baseline_kitti(tmp_path):
    rows = {"P0": [50, 0, 32, 0, 0, 50, 24, 0, 0, 0, 1, 0], "P1": [50, 0, 32, 25, 0, 50, 24, 0, 0, 0, 1, 0]}
    seq = write_kitti_odometry(tmp_path, calib_rows=rows)
    with pytest.raises(VslamError, match="baseline -0.5 m is not positive") as e:
        open_sequence(seq)
    assert str(seq / "calib.txt") in str(e.value)


def test_non_positive_baseline_folder(tmp_path):
    kitti = kitti_odometry_seq()
    left = sorted((kitti / "image_0").glob("*.png"))[:1]
    right = sorted((kitti / "image_1").glob("*.png"))[:1]
    K = [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]]
    calib = {"image_size": [1241, 376], "left": {"K": K, "D": [0] * 5}, "right": {"K": K, "D": [0] * 5},
             "R": np.eye(3).tolist(), "T": [0.5, 0, 0]}
    folder = make_folder(tmp_path / "f", right, left, calib)
    with pytest.raises(VslamError, match="not positive") as e:
        open_sequence(folder)
    assert str(folder / "calib.yaml") in str(e.value)


def test_times_length_differs(tmp_path):
    seq = write_kitti_odometry(tmp_path, times=5)
    with pytest.raises(VslamError, match="5 timestamps but there are 3 frames") as e:
        open_sequence(seq)
    assert str(seq / "times.txt") in str(e.value)


def test_kitti_raw_timestamps_length_differs(tmp_path):
    drive = tmp_path / "2011_01_01" / "2011_01_01_drive_0001_sync"
    src = data_path("kitti_raw", "2011_09_26")
    (drive.parent / "calib_cam_to_cam.txt").parent.mkdir(parents=True)
    (drive.parent / "calib_cam_to_cam.txt").symlink_to(src / "calib_cam_to_cam.txt")
    frames = sorted((src / "2011_09_26_drive_0001_sync" / "image_00" / "data").glob("*.png"))[:2]
    for cam in ("image_00", "image_01"):
        (drive / cam / "data").mkdir(parents=True)
        for f in frames:
            (drive / cam / "data" / f.name).symlink_to(src / "2011_09_26_drive_0001_sync" / cam / "data" / f.name)
    (drive / "image_00" / "timestamps.txt").write_text("2011-09-26 13:02:25.967790592\n")
    with pytest.raises(VslamError, match="1 timestamps but there are 2 frames") as e:
        open_sequence(drive)
    assert str(drive / "image_00" / "timestamps.txt") in str(e.value)


def test_image_size_differs_from_calibration(tmp_path):
    ref = open_sequence(euroc_dir())
    calib = euroc_calibration()
    calib["image_size"] = [640, 480]
    folder = make_folder(tmp_path / "f", ref._left[:1], ref._right[:1], calib)
    with pytest.raises(VslamError, match="image_size 640x480"):
        open_sequence(folder)


def test_calib_yaml_missing_key(tmp_path):
    ref = open_sequence(euroc_dir())
    calib = euroc_calibration()
    del calib["T"]
    folder = make_folder(tmp_path / "f", ref._left[:1], ref._right[:1], calib)
    with pytest.raises(VslamError, match="no 'T' entry") as e:
        open_sequence(folder)
    assert str(folder / "calib.yaml") in str(e.value)


def test_ground_truth_count_differs(tmp_path):
    gt = tmp_path / "gt.txt"
    np.savetxt(gt, np.tile(np.eye(4)[:3].reshape(1, 12), (2, 1)))
    with pytest.raises(VslamError, match="one pose per frame"):
        open_sequence(write_kitti_odometry(tmp_path / "k"), gt=gt)
