"""The posterior-mean disparity (Tweedie, mapping/disparity_prior.py) against exact truth: Monte Carlo disparities
drawn from known scene priors, and the closed-form slope of a log-normal density."""

from __future__ import annotations

import numpy as np

from vslam.mapping.disparity_noise import debias_points_along_rays
from vslam.mapping.disparity_prior import log_density_slope, posterior_debias_factor


def _regression_factor(d_true: np.ndarray, d_placed: np.ndarray) -> float:
    """The factor a pure forward step solved on points at the placed inverse depths comes out by:
    sum(rho rho^) / sum(rho^2) (errors in variables)."""
    return float(np.sum(d_true * d_placed) / np.sum(d_placed * d_placed))


def test_log_density_slope_of_a_log_normal_sample():
    """u = log d ~ N(mu, s^2): the kernel estimate's slope is -(u - mu) / (s^2 + h^2) (the kernel widens it)."""
    rng = np.random.default_rng(0)
    mu, s, h = np.log(10.0), 0.6, 0.2
    sample = np.exp(rng.normal(mu, s, 8000))
    q = np.exp(mu + np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * s)
    got = log_density_slope(q, sample, h)
    want = -(np.log(q) - mu) / (s * s + h * h)
    np.testing.assert_allclose(got, want, atol=0.15)


def test_leave_one_out_leaves_each_points_own_kernel_out():
    """With the query equal to the sample, leave-one-out equals the slope of the sample without that point."""
    rng = np.random.default_rng(1)
    d = np.exp(rng.normal(2.0, 0.5, 50))
    loo = log_density_slope(d, d, 0.1, leave_one_out=True)
    for i in (0, 17, 49):
        np.testing.assert_allclose(loo[i], log_density_slope(d[i:i + 1], np.delete(d, i), 0.1)[0], rtol=1e-9)


def _far_band_errors(prior: str, sigma: float, n: int = 10000, seed: int = 2):
    """Per method, the mean disparity error (px) and the regression factor of the points with measured disparity
    below 8 px (beyond ~50 m on KITTI) from a scene prior: 'log-uniform' (p_d ~ 1 / d over 1.5-60 px) or
    'horizon' (log-normal around 6 px, few points beyond the last facades)."""
    rng = np.random.default_rng(seed)
    if prior == "log-uniform":
        d = np.exp(rng.uniform(np.log(1.5), np.log(60.0), n))
    else:
        d = np.exp(rng.normal(np.log(6.0), 0.5, n))
    m = d + rng.normal(0.0, sigma, n)
    keep = m >= 0.25  # the matcher's minimum disparity: a truncation on the measurement
    d, m = d[keep], m[keep]
    far = m < 8.0
    placed = {
        "raw": m,
        "jensen k=2": m + 2.0 * sigma**2 / m,
        "posterior": m + posterior_debias_factor(m, m, 0.1, leave_one_out=True) * sigma**2 / m,
    }
    return {k: (float(np.mean(v[far] - d[far])), _regression_factor(d[far], v[far])) for k, v in placed.items()}


def test_posterior_places_far_points_without_bias_under_two_priors():
    """A far point's measured disparity is biased by the selection on it (Tweedie: E[d | d^] - d^ = sigma^2
    (log p)'), and a step solved on noisy inverse depths is attenuated; the posterior mean removes both: mean
    error within 0.01 px and the step's regression factor within 0.1 % of 1 under either prior, where the Jensen
    debias (d + 2 sigma^2 / d) is off by more than 0.5 %, and the raw disparity is attenuated where the
    log-disparity density is flat."""
    for prior in ("log-uniform", "horizon"):
        r = _far_band_errors(prior, 0.3)
        err_post, lam_post = r["posterior"]
        assert abs(err_post) < 0.01, (prior, r)
        assert abs(lam_post - 1.0) < 0.001, (prior, r)
        assert r["jensen k=2"][0] > 0.02 and r["jensen k=2"][1] < 0.995, (prior, r)
    r = _far_band_errors("log-uniform", 0.3)
    assert r["raw"][1] < 0.999, r


def test_posterior_factor_is_minus_one_for_a_log_uniform_scene():
    """p_d ~ 1 / d (a flat log-disparity density): k = g - 1 = -1, the point goes farther by sigma^2 / d."""
    rng = np.random.default_rng(3)
    sample = np.exp(rng.uniform(np.log(1.0), np.log(100.0), 20000))
    k = posterior_debias_factor(np.array([3.0, 10.0, 30.0]), sample, 0.2)
    np.testing.assert_allclose(k, -1.0, atol=0.15)


def test_negative_factor_moves_points_away_along_the_ray():
    """debias_points_along_rays with k < 0 moves a point away from the centre by |k| var_r / r (closed form)."""
    pos = np.array([[0.0, 0.0, 50.0], [30.0, 0.0, 40.0]])
    cov = np.tile(np.eye(3) * 4.0, (2, 1, 1))
    out = debias_points_along_rays(pos, cov, np.zeros(3), np.array([-1.0, 2.0]))
    r = np.linalg.norm(pos, axis=1)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), r + np.array([1.0, -2.0]) * 4.0 / r, rtol=1e-12)
