"""Stereo matching: sub-pixel disparity on a synthetic shifted image, depth and its uncertainty, KITTI vs SGBM."""

from __future__ import annotations

import cv2
import numpy as np

from conftest import data_path
from vslam.tracking.features import OrbExtractor
from vslam.params import FeatureParams, StereoParams
from vslam.tracking.features import hamming_pairs
from vslam.tracking.stereo_matching import (
    _zero_mean_sad, band_best_two, band_pairs, best_two_sparse, match_stereo, subpixel_right_column,
)
from vslam.geometry.camera import StereoCamera

CAM = StereoCamera(700.0, 700.0, 320.0, 240.0, 0.5, 640, 480)


def _texture(seed: int = 0, shape=(480, 640)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (shape[0] // 4, shape[1] // 4)).astype(np.float32)
    img = cv2.resize(noise, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.2), 0, 255).astype(np.uint8)


def _shifted(img: np.ndarray, d: float) -> np.ndarray:
    """The image as a right camera sees a fronto-parallel plane at disparity d: x_right = x_left - d."""
    M = np.float32([[1, 0, -d], [0, 1, 0]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_subpixel_disparity_of_a_known_shift():
    left = _texture()
    for d in (7.25, 12.5, 20.8):
        right = _shifted(left, d)
        rng = np.random.default_rng(3)
        u = rng.uniform(60, 580, 300).round()
        v = rng.uniform(30, 450, 300).round()
        start = np.round(u - d) + rng.integers(-2, 3, 300)  # a descriptor match within +-2 px
        ur, ul0, ok = subpixel_right_column(left, right, u, v, start, 5, 4)
        assert ok.mean() > 0.9
        err = (ul0 - ur)[ok] - d
        assert abs(np.median(err)) < 0.05
        assert np.sqrt(np.mean(err**2)) < 0.15


def _zero_mean_sad_numpy(left_img, right_img, v, ul, ur, w, L):
    """The numpy formulation the numba kernel replaced (float32, patch means from cumulated column sums)."""
    dy = np.arange(-w, w + 1)
    rows = (v[:, None] + dy)[:, :, None]
    left = left_img[rows, (ul[:, None] + dy)[:, None, :]].astype(np.float32)
    strip = right_img[rows, (ur[:, None] + np.arange(-w - L, w + L + 1))[:, None, :]].astype(np.float32)
    left -= left.mean(axis=(1, 2), keepdims=True)
    n, size, n_off = len(v), 2 * w + 1, 2 * L + 1
    cols = np.zeros((n, strip.shape[2] + 1), np.float32)
    np.cumsum(strip.sum(axis=1), axis=1, out=cols[:, 1:])
    means = (cols[:, size:] - cols[:, :-size]) / (size * size)
    sad = np.empty((n, n_off), np.float32)
    for o in range(n_off):
        sad[:, o] = np.abs(strip[:, :, o : o + size] - left - means[:, o, None, None]).reshape(n, -1).sum(axis=1)
    return sad


def test_zero_mean_sad_kernel_equals_numpy():
    rng = np.random.default_rng(1)
    left = _texture(2)
    right = np.clip(_shifted(left, 9.3).astype(np.int16) + rng.integers(-6, 7, left.shape), 0, 255).astype(np.uint8)
    for w, L in ((5, 4), (3, 2), (1, 1)):
        n = 400
        v = rng.integers(w, 480 - w, n)
        ul = rng.integers(w + L + 40, 640 - w - L, n)
        ur = ul - rng.integers(0, 40, n)
        got = _zero_mean_sad(left, right, v, ul, ur, w, L)
        assert got.dtype == np.float32
        want = _zero_mean_sad_numpy(left, right, v, ul, ur, w, L)
        # float32 sums of up to 121 terms in another order: equal to float32 rounding, and the same best offsets
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)
        assert np.mean(np.argmin(got, axis=1) == np.argmin(want, axis=1)) > 0.999


def test_band_best_two_equals_the_numpy_passes():
    left = _texture(7)
    right = _shifted(left, 15.4)
    ex = OrbExtractor(FeatureParams(n_features=1500))
    fl, fr = ex.extract(left), ex.extract(right)
    # Duplicated right features give equal distances: ties must go to the first in row order, as the sort did.
    fr = type(fr)(*(np.concatenate([a, a]) for a in (fr.uv, fr.octave, fr.angle, fr.response, fr.desc)))
    p = StereoParams()
    for tol, max_d, gap in ((p.row_tolerance, 60.0, p.max_octave_gap), (4.0, 25.0, 0), (1.0, 200.0, 2)):
        half = tol * ex.scales[fl.octave]
        qi, ti = band_pairs(fl.uv[:, 1], half, fr.uv[:, 1])
        d = fl.uv[qi, 0] - fr.uv[ti, 0]
        ok = (d >= 0.0) & (d <= max_d) & (np.abs(fr.octave[ti] - fl.octave[qi]) <= gap)
        qi, ti = qi[ok], ti[ok]
        want = best_two_sparse(qi, ti, hamming_pairs(fl.desc, qi, fr.desc, ti), len(fl))
        got = band_best_two(fl, fr, half, max_d, gap)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
        assert (got[0] >= 0).sum() > 100


def test_match_stereo_on_synthetic_plane():
    left = _texture(5)
    d = 24.3  # z = 14.4 m, nearer than 40 baselines (20 m)
    right = _shifted(left, d)
    ex = OrbExtractor(FeatureParams(n_features=1000))
    fl, fr = ex.extract(left), ex.extract(right)
    s = match_stereo(fl, fr, left, right, CAM, StereoParams(), ex.scales)
    assert s.valid.sum() > 300
    # (a parabola through SAD costs is biased towards whole pixels: measured median 24.25 for the true 24.3)
    np.testing.assert_allclose(np.median(s.disparity[s.valid]), d, atol=0.06)
    assert np.mean(np.abs(s.disparity[s.valid] - d) < 0.5) > 0.95
    # Depth and its first-order sigma: z = f b / d, sigma_z = z^2 / (f b) * sigma_d.
    z = CAM.bf / s.disparity[s.valid]
    np.testing.assert_allclose(s.depth[s.valid], z)
    np.testing.assert_allclose(s.depth_sigma[s.valid], z**2 / CAM.bf * StereoParams().disparity_sigma_px)
    assert not s.far[s.valid].any()
    np.testing.assert_allclose(s.u_right[s.valid], fl.uv[s.valid, 0] - s.disparity[s.valid])


def test_far_points_are_flagged():
    left = _texture(6)
    right = _shifted(left, 5.0)  # z = 350 / 5 = 70 m > 40 baselines (20 m)
    ex = OrbExtractor(FeatureParams(n_features=800))
    fl, fr = ex.extract(left), ex.extract(right)
    s = match_stereo(fl, fr, left, right, CAM, StereoParams(), ex.scales)
    assert s.valid.sum() > 200
    assert s.far[s.valid].mean() > 0.95
    # Unmatched features have no depth.
    assert np.all(np.isinf(s.depth[~s.valid])) and np.all(np.isnan(s.u_right[~s.valid]))


def kitti_pair() -> tuple[np.ndarray, np.ndarray, StereoCamera]:
    """KITTI raw 0001's first rectified pair (uint8) and its rig; skips without the shared data."""
    root = data_path("kitti_raw", "2011_09_26", "2011_09_26_drive_0001_sync")
    left = cv2.imread(str(root / "image_00" / "data" / "0000000000.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(root / "image_01" / "data" / "0000000000.png"), cv2.IMREAD_GRAYSCALE)
    return left, right, StereoCamera(721.5377, 721.5377, 609.5593, 172.854, 0.5372, left.shape[1], left.shape[0])


def assert_agrees_with_sgbm(left: np.ndarray, right: np.ndarray, uv: np.ndarray, disparity: np.ndarray) -> None:
    """Disparities (N,) px at left positions uv (N, 2) against OpenCV's SGBM where it has one: median |error| <
    0.3 px, fewer than 5 % beyond 2 px."""
    sgbm = cv2.StereoSGBM_create(0, 128, 5, P1=200, P2=800, uniquenessRatio=10, mode=cv2.STEREO_SGBM_MODE_HH)
    D = sgbm.compute(left, right).astype(np.float32) / 16.0
    px = np.rint(uv).astype(int)
    ref = D[px[:, 1], px[:, 0]]
    m = ref > 0
    err = disparity[m] - ref[m]
    assert np.median(np.abs(err)) < 0.3
    assert np.mean(np.abs(err) > 2.0) < 0.05


def test_kitti_disparities_agree_with_sgbm():
    left, right, cam = kitti_pair()
    ex = OrbExtractor(FeatureParams())
    fl, fr = ex.extract(left), ex.extract(right)
    s = match_stereo(fl, fr, left, right, cam, StereoParams(), ex.scales)
    assert s.valid.sum() > 600
    assert_agrees_with_sgbm(left, right, fl.uv[s.valid], s.disparity[s.valid])


def test_packed_key_order_equals_lexsort():
    """The fast stable (group, distance) order equals np.lexsort for integer and float distances."""
    from vslam.tracking.stereo_matching import _group_then_distance_order

    rng = np.random.default_rng(3)
    g = rng.integers(0, 300, 5000)
    for d in (rng.integers(0, 256, 5000).astype(np.int32), rng.random(5000)):
        np.testing.assert_array_equal(_group_then_distance_order(g, d), np.lexsort((d, g)))
