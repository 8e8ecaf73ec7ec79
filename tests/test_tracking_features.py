"""ORB extraction with grid bucketing, and the Hamming distance."""

from __future__ import annotations

import cv2
import numpy as np

from conftest import data_path
from vslam.tracking.features import OrbExtractor, bucket_select, hamming, hamming_pairs
from vslam.params import FeatureParams


def test_hamming_matches_bit_count_oracle():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    oracle = np.unpackbits(a ^ b, axis=1).sum(axis=1)
    np.testing.assert_array_equal(hamming(a, b), oracle)
    # OpenCV's own Hamming norm agrees.
    assert hamming(a[0], b[0]) == cv2.norm(a[0], b[0], cv2.NORM_HAMMING)
    # Broadcasting: every pair.
    assert hamming(a[:, None, :], b[None, :, :]).shape == (50, 50)
    # Indexed pairs (repeated and unordered indices) against OpenCV's norm of each pair.
    ia, ib = rng.integers(0, 50, 200), rng.integers(0, 50, 200)
    expected = [cv2.norm(a[i], b[j], cv2.NORM_HAMMING) for i, j in zip(ia, ib)]
    np.testing.assert_array_equal(hamming_pairs(a, ia, b, ib), expected)
    assert hamming_pairs(a, ia[:0], b, ib[:0]).shape == (0,)


def test_bucket_select_spreads_budget_over_cells():
    rng = np.random.default_rng(1)
    # 900 strong keypoints crowded in one 50x50 cell, 81 weak ones spread over the rest of a 500x500 image.
    crowd = rng.uniform(0, 50, (900, 2))
    gx, gy = np.meshgrid(np.arange(9), np.arange(9))
    spread = np.column_stack([gx.ravel(), gy.ravel()]) * 50.0 + 75.0  # one in each of 81 cells but the crowd's
    uv = np.vstack([crowd, spread])
    response = np.concatenate([rng.uniform(50, 100, 900), rng.uniform(8, 15, 81)])
    idx = bucket_select(uv, response, 500, 500, 50, 200, strong=20)
    assert len(idx) == 200
    # All weak spread-out corners are kept (each is the best of its cell), the crowd only fills the rest.
    assert np.sum(idx >= 900) == 81
    # Within the crowd, the strongest are chosen.
    chosen = idx[idx < 900]
    assert response[chosen].min() >= np.sort(response[:900])[-len(chosen)]


def test_bucket_select_weak_corners_only_in_their_own_cell():
    # One cell full of weak corners and one strong corner elsewhere: the extra budget is not given to weak ones.
    uv = np.array([[10.0, 10.0], [12.0, 12.0], [14.0, 14.0], [300.0, 300.0]])
    response = np.array([10.0, 9.0, 8.0, 50.0])
    idx = bucket_select(uv, response, 400, 400, 50, 3, strong=20)
    assert set(idx.tolist()) == {0, 3}


def test_orb_on_kitti_image_covers_the_image():
    img = cv2.imread(str(data_path("kitti_odometry", "sequences", "S2", "image_0", "000000.png")), cv2.IMREAD_GRAYSCALE)
    ex = OrbExtractor(FeatureParams())
    f = ex.extract(img)
    assert 1500 <= len(f) <= 2000
    assert f.desc.shape == (len(f), 32) and f.desc.dtype == np.uint8
    assert f.uv[:, 0].min() >= 0 and f.uv[:, 0].max() < img.shape[1]
    # Features reach every horizontal fifth of the image.
    assert len(np.unique((f.uv[:, 0] // (img.shape[1] / 5)).astype(int))) == 5
    assert f.octave.min() == 0 and f.octave.max() <= 7
    # Deterministic.
    g = ex.extract(img)
    np.testing.assert_array_equal(f.uv, g.uv)
