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


def _multi_level_orb(p: FeatureParams) -> cv2.ORB:
    """One cv2.ORB over the whole pyramid with the extractor's settings (the oracle)."""
    return cv2.ORB_create(nfeatures=int(p.n_features * p.pool_factor), scaleFactor=p.scale_factor, nlevels=p.n_levels,
                          edgeThreshold=p.edge_threshold, fastThreshold=p.fast_threshold_low,
                          scoreType=cv2.ORB_FAST_SCORE, patchSize=p.patch_size)


def test_shared_pyramid_equals_opencv_multi_level_orb():
    # The extractor builds the pyramid once and runs a one-level cv2.ORB per level; one multi-level cv2.ORB must
    # find the same pool (level, position, angle, response) and give the same descriptors for the kept ones. An odd
    # size (1242 x 375, KITTI raw) exercises the level rounding (862.5 -> 862 in OpenCV's float arithmetic).
    img = cv2.imread(str(data_path("kitti_odometry", "sequences", "S2", "image_0", "000000.png")), cv2.IMREAD_GRAYSCALE)
    p = FeatureParams()
    ex = OrbExtractor(p)
    for im in (img, np.ascontiguousarray(cv2.resize(img, (1242, 375)))):
        orb = _multi_level_orb(p)
        pool = orb.detect(im, None)
        f = ex.extract(im)
        scales = p.scale_factor ** np.arange(p.n_levels)
        # Kept features are pool members: same level, position (with the half-pixel level convention), angle and
        # response.
        pool_oct = np.array([k.octave for k in pool])
        pool_uv = cv2.KeyPoint_convert(pool).astype(np.float64)
        pos = f.uv - (0.5 * (scales[f.octave] - 1.0))[:, None]
        for level in np.unique(f.octave):
            mine, theirs = np.flatnonzero(f.octave == level), np.flatnonzero(pool_oct == level)
            d = np.abs(pos[mine, None, :] - pool_uv[None, theirs, :]).max(axis=2)
            nearest = theirs[np.argmin(d, axis=1)]
            assert d.min(axis=1).max() < 1e-3
            np.testing.assert_allclose(f.angle[mine], [pool[i].angle for i in nearest], atol=1e-3)
            np.testing.assert_array_equal(f.response[mine], [pool[i].response for i in nearest])
        # The same selection as bucketing the multi-level pool, and the same descriptors.
        uv_pool = cv2.KeyPoint_convert(pool).astype(np.float64)
        resp = np.array([k.response for k in pool])
        idx = bucket_select(uv_pool, resp, im.shape[1], im.shape[0], p.cell_size, p.n_features, p.fast_threshold)
        assert len(idx) == len(f)
        kept, desc = orb.compute(im, [pool[i] for i in idx.tolist()])
        assert len(kept) == len(f)
        np.testing.assert_allclose(cv2.KeyPoint_convert(kept) + (0.5 * (scales[f.octave] - 1.0))[:, None], f.uv,
                                   atol=1e-3)
        np.testing.assert_array_equal(desc, f.desc)
