"""The ground truth's own scatter: zero on smooth motion, sigma*sqrt(3) on white noise, the shared clip's value."""

from pathlib import Path

import numpy as np
import pytest

from vslam.errors import VslamError
from vslam.evaluation.gt_noise import centre_leverage, ground_truth_scatter, scatter_or_none

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RAW_GT = DATA / "kitti_raw" / "ground_truth" / "2011_09_26_drive_0001_sync.txt"
RAW_SEQ = DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"


def _path(t: np.ndarray) -> np.ndarray:
    return np.column_stack([10 * np.sin(t / 5), 0.3 * t, 5 * np.cos(t / 7)])


def test_quadratic_motion_has_no_scatter():
    t = np.arange(60) * 0.1
    p = np.column_stack([1 + 2 * t + 0.5 * t**2, -t, 3 * t**2])  # exactly quadratic: every local fit is exact
    assert ground_truth_scatter(t, p) < 1e-9


def test_white_noise_reads_sigma_sqrt3():
    rng = np.random.default_rng(1)
    t = np.arange(2000) * 0.1
    sigma = 0.03
    est = ground_truth_scatter(t, _path(t) + rng.normal(0, sigma, (len(t), 3)))
    assert est == pytest.approx(sigma * np.sqrt(3), rel=0.05)


def test_leverage_matches_closed_form():
    # Degree 0 (a local mean over n samples): the centre's leverage is 1/n.
    assert centre_leverage(np.arange(-7, 8) * 0.1, 0) == pytest.approx(1 / 15)


def test_too_short_or_unordered():
    t = np.arange(10) * 0.1
    with pytest.raises(VslamError, match="too short"):
        ground_truth_scatter(t, _path(t))
    assert scatter_or_none(t, _path(t)) is None
    t2 = np.arange(40) * 0.1
    assert scatter_or_none(t2[::-1], _path(t2)) is None


@pytest.mark.skipif(not RAW_GT.exists(), reason=f"shared KITTI raw ground truth absent ({RAW_GT})")
def test_kitti_raw_0001_scatter():
    """raw 0001's OXTS-derived poses scatter by ~3 cm per frame (the data README: 'a few cm'), so an APE RMSE
    near 0.03 m there is the reference's limit, not the estimate's."""
    from vslam.datasets import open_sequence

    seq = open_sequence(RAW_SEQ)
    g = np.loadtxt(RAW_GT).reshape(-1, 3, 4)[:, :, 3]
    s = ground_truth_scatter(seq.timestamps(), g)
    assert 0.02 < s < 0.05
