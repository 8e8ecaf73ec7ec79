"""Stereo without right-image features (frontend.stereo.method 'block'): coarse block-matching candidates refined
at level 0, against known shifts, the descriptor matcher and the KITTI images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vslam.config import load_config
from vslam.errors import VslamError
from vslam.params import FeatureParams, StereoParams
from vslam.tracking.block_stereo import (
    bm_disparities, candidate_right_columns, coarse_disparity, coarse_levels, match_stereo_block,
)
from vslam.tracking.features import OrbExtractor
from vslam.tracking.stereo_matching import match_stereo, subpixel_right_column
from test_tracking_stereo import CAM, _shifted, _texture, assert_agrees_with_sgbm, kitti_pair

BLOCK = StereoParams(method="block")


def test_coarse_pixel_centres_and_disparity_count():
    img = np.zeros((64, 96), np.uint8)
    img[32, 48] = 255  # a level-0 spike at (48, 32) peaks at coarse (12, 8) on level 2 (x_c = x_0 / 4)
    c = coarse_levels(img, 2)
    assert c.shape == (16, 24)
    assert np.unravel_index(np.argmax(c), c.shape) == (8, 12)
    assert bm_disparities(128.0, 2) == 32
    assert bm_disparities(129.0, 2) == 48
    assert bm_disparities(10.0, 0) == 16


@pytest.mark.parametrize("d", [6.4, 17.75, 31.2, 88.6])
def test_block_candidates_find_a_known_shift(d):
    left = _texture(4)
    right = _shifted(left, d)
    cd = coarse_disparity(left, right, BLOCK)
    assert cd.factor == 4
    rng = np.random.default_rng(1)
    uv = np.column_stack([rng.uniform(d + 20, 620, 400), rng.uniform(20, 460, 400)])
    cand = candidate_right_columns(cd, uv)
    found = np.isfinite(cand)
    assert found.mean() > 0.9
    # A coarse pixel is 4 level-0 px: the candidate lies within the refinement's +-6 px of the true column.
    assert np.mean(np.abs((uv[found, 0] - cand[found]) - d) <= BLOCK.block_refine_search) > 0.99


def _plane_pair(seed: int, d: float, n_features: int):
    """A textured fronto-parallel plane at disparity d px: left and right images, the extractor, the left
    features and their block-matching depths."""
    left = _texture(seed)
    right = _shifted(left, d)
    ex = OrbExtractor(FeatureParams(n_features=n_features))
    fl = ex.extract(left)
    return left, right, ex, fl, match_stereo_block(fl, coarse_disparity(left, right, BLOCK), left, right, CAM, BLOCK)


def test_block_matching_sub_pixel_disparity_equals_the_descriptor_path():
    d = 24.3
    left, right, ex, fl, s = _plane_pair(5, d, 1000)
    ref = match_stereo(fl, ex.extract(right), left, right, CAM, StereoParams(), ex.scales)
    assert s.valid.sum() >= 0.95 * ref.valid.sum()
    np.testing.assert_allclose(np.median(s.disparity[s.valid]), d, atol=0.06)
    assert np.mean(np.abs(s.disparity[s.valid] - d) < 0.5) > 0.95
    # Both refine the same level-0 SAD: where both matched, the disparities agree.
    both = s.valid & ref.valid
    assert np.mean(np.abs(s.disparity[both] - ref.disparity[both]) < 1e-9) > 0.98
    np.testing.assert_allclose(s.u_right[s.valid], fl.uv[s.valid, 0] - s.disparity[s.valid])
    z = CAM.bf / s.disparity[s.valid]
    np.testing.assert_allclose(s.depth[s.valid], z)


def test_features_at_the_left_border_get_a_depth():
    # StereoBM leaves its first numDisparities coarse columns unmatched; the replicated margin gives them a match.
    d = 10.0
    _, _, _, fl, s = _plane_pair(8, d, 1500)
    near_left = (fl.uv[:, 0] > d + 30) & (fl.uv[:, 0] < BLOCK.block_max_disparity_px)
    assert near_left.sum() > 20
    assert s.valid[near_left].mean() > 0.8
    np.testing.assert_allclose(np.median(s.disparity[near_left & s.valid]), d, atol=0.1)


def test_block_method_on_kitti_agrees_with_sgbm():
    left, right, cam = kitti_pair()
    ex = OrbExtractor(FeatureParams())
    fl = ex.extract(left)
    s = match_stereo_block(fl, coarse_disparity(left, right, BLOCK), left, right, cam, BLOCK)
    ref = match_stereo(fl, ex.extract(right), left, right, cam, StereoParams(), ex.scales)
    assert s.valid.sum() > ref.valid.sum()
    assert_agrees_with_sgbm(left, right, fl.uv[s.valid], s.disparity[s.valid])


def test_block_settings_are_checked():
    with pytest.raises(VslamError, match="frontend.stereo.method"):
        load_config(overrides={"frontend": {"stereo": {"method": "sgbm"}}})
    with pytest.raises(VslamError, match="block_size"):
        load_config(overrides={"frontend": {"stereo": {"block_size": 8}}})
    with pytest.raises(VslamError, match="block_level"):
        load_config(overrides={"frontend": {"stereo": {"block_level": 5}}})


def test_distinct_ratio_rejects_a_cost_flat_along_the_row():
    # Horizontal stripes look the same at every column: the SAD along the row is flat and a candidate is a guess.
    rows = np.random.default_rng(2).uniform(0, 255, 480).astype(np.float32)
    stripes = np.repeat(cv2.GaussianBlur(rows[:, None], (1, 0), 2.0), 640, axis=1)
    left = np.clip(stripes, 0, 255).astype(np.uint8)
    left[:, 320:] = _texture(9)[:, 320:]  # the right half textured in both directions
    right = _shifted(left, 12.0)
    noise = np.random.default_rng(3)
    left, right = (np.clip(im + noise.normal(0, 2.0, im.shape), 0, 255).astype(np.uint8) for im in (left, right))
    u = np.tile([150.0, 200.0, 450.0, 500.0], 50)
    v = np.repeat(np.linspace(40, 440, 50), 4)
    start = u - 12.0 + np.tile([2.0, -1.0, 2.0, -1.0], 50)  # candidates a few px off, as a coarse level gives them
    stripe = u < 320
    _, _, ok_all = subpixel_right_column(left, right, u, v, start, 5, 6)
    ur, ul0, ok = subpixel_right_column(left, right, u, v, start, 5, 6, distinct_ratio=0.8)
    assert ok_all[stripe].mean() > 0.5  # without the check, the flat costs pass (a guess between equals)
    assert not ok[stripe].any()
    assert ok[~stripe].mean() > 0.9
    np.testing.assert_allclose(np.median((ul0 - ur)[~stripe & ok]), 12.0, atol=0.1)


def test_block_method_runs_the_sample_without_right_features(tmp_path, monkeypatch):
    from conftest import ROOT
    from vslam.config import Config
    from vslam.datasets import open_sequence
    from vslam.pipeline import run_pipeline

    images = []
    extract = OrbExtractor.extract
    monkeypatch.setattr(OrbExtractor, "extract", lambda self, image: images.append(image) or extract(self, image))
    seq = open_sequence(ROOT / "sequences" / "sample")
    cfg = Config()
    cfg.run.progress, cfg.run.max_frames, cfg.run.report, cfg.run.export_colmap = False, 60, False, False
    cfg.frontend.stereo.method = "block"
    summary = run_pipeline(seq, tmp_path, cfg)
    assert summary.lost_frames == []
    # One extraction per frame (the left image; loop closing reuses the keyframe's features).
    assert len(images) == 60
    # Against the sample's ground truth (the descriptor path measures 0.034-0.036 m here).
    assert summary.metrics["ape"]["rmse"] < 0.05
