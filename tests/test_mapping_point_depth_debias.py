"""Depth of a map point made from one stereo view (mapping.keyframes._debiased): fx b / d of a noisy disparity is
biased far by about sigma^2 / d^2; with map.point_depth_debias = 1 the mean over many noisy views is the true depth."""

from __future__ import annotations

import numpy as np

from vslam.mapping.keyframes import _debiased
from vslam.params import FrontendParams


def _mean_depth_ratio(k: float, d_true: float, octave_scale: float, n: int = 200_000) -> float:
    """Mean of (fx b / d') / (fx b / d_true) over n Gaussian disparity draws (sigma: the model's, times the octave)."""
    p = FrontendParams()
    p.map.point_depth_debias = k
    p.map.point_depth_debias_octave = True  # the octave-scaled model, against noise of that sigma
    sigma = p.stereo.disparity_sigma_px * octave_scale
    rng = np.random.default_rng(7)
    d = d_true + sigma * rng.standard_normal(n)
    return float(np.mean(d_true / _debiased(d, np.full(n, octave_scale), p)))


def test_one_view_depth_is_biased_far_without_the_correction():
    # closed form to second order: E[1/(d + n)] = (1/d)(1 + sigma^2 / d^2)
    for d, s in ((6.0, 1.0), (4.0, 1.44)):
        sigma = 0.35 * s
        assert _mean_depth_ratio(0.0, d, s) - 1.0 > 0.7 * sigma**2 / d**2


def test_corrected_depth_is_unbiased():
    for d, s in ((6.0, 1.0), (4.0, 1.44), (12.0, 2.07)):
        sigma = 0.35 * s
        bias = _mean_depth_ratio(1.0, d, s) - 1.0
        assert abs(bias) < 0.25 * sigma**2 / d**2 + 2e-5


def test_octave_free_debias_is_unbiased_for_level0_noise_at_every_octave():
    # map.point_depth_debias_octave off: the disparity is refined on a level-0 patch, so its noise is the model's
    # sigma at every octave; the debias then takes that sigma, and the mean depth is unbiased whatever the octave
    p = FrontendParams()
    p.map.point_depth_debias = 1.0
    p.map.point_depth_debias_octave = False
    sigma, n = p.stereo.disparity_sigma_px, 200_000
    rng = np.random.default_rng(11)
    for d_true, octave_scale in ((5.0, 1.0), (5.0, 2.07), (8.0, 2.99)):
        d = d_true + sigma * rng.standard_normal(n)
        ratio = float(np.mean(d_true / _debiased(d, np.full(n, octave_scale), p)))
        assert abs(ratio - 1.0) < 0.25 * sigma**2 / d_true**2 + 2e-5
    # the octave-scaled model would over-correct that noise at a coarse octave by (2.99^2 - 1) sigma^2 / d^2
    p.map.point_depth_debias_octave = True
    d = 8.0 + sigma * rng.standard_normal(n)
    ratio = float(np.mean(8.0 / _debiased(d, np.full(n, 2.99), p)))
    assert ratio - 1.0 < -0.7 * (2.99**2 - 1.0) * sigma**2 / 64.0
