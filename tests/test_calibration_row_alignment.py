"""Row alignment of rectified stereo pairs (vslam.calibration.row_alignment) against known vertical shifts of the
right image of the built-in sample (rendered with an exact rig: rows aligned by construction)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.calibration.row_alignment import (
    RowAlignment, estimate_row_alignment, fit_row_alignment, row_offsets, shift_rows,
)
from vslam.datasets import open_sequence
from vslam.errors import VslamError
from vslam.params import FrontendParams
from vslam.tracking.features import OrbExtractor, pyramid_scales
from vslam.tracking.stereo_matching import match_stereo

ROOT = Path(__file__).resolve().parents[1]
FRAMES = (0, 40, 80, 120)


def _measure(shift: RowAlignment | None = None, iterations: int = 3) -> tuple[RowAlignment, object]:
    """Row alignment read on sample frames FRAMES, their right images shifted by `shift` first."""
    seq = open_sequence(ROOT / "sequences" / "sample")
    p = FrontendParams()
    ex, scales, cam = OrbExtractor(p.features), pyramid_scales(p.features), seq.camera
    pairs = []
    for i in FRAMES:
        fr = seq[i]
        right = fr.right if shift is None else shift_rows(fr.right, shift, cam.cx, cam.cy)
        fl = ex.extract(fr.left)
        d = match_stereo(fl, ex.extract(right), fr.left, right, cam, p.stereo, scales)
        k = np.flatnonzero(d.valid)
        pairs.append((fr.left, right, fl.uv[k, 0], fl.uv[k, 1], d.u_right[k]))
    return estimate_row_alignment(pairs, cam.cx, cam.cy, iterations), cam


def test_aligned_rig_reads_zero():
    fit, _ = _measure()
    assert fit.n > 1000
    assert abs(fit.offset_px) < 0.02 and abs(fit.median_px) < 0.02
    assert abs(fit.slope_u) < 1e-4 and abs(fit.slope_v) < 3e-4


def test_known_offset_and_roll_are_recovered():
    true = RowAlignment(0.30, -8e-4, 0.0, 0.30, 0)  # a roll of -0.8 mrad, as KITTI raw 0001 reads
    fit, cam = _measure(true)
    assert fit.offset_px == pytest.approx(true.offset_px, abs=0.02)
    # (the iterations settle at 0.289 px and -0.73e-3: a tenth short on the roll, which the tolerances say)
    assert fit.slope_u == pytest.approx(true.slope_u, abs=1e-4)
    assert abs(fit.slope_v) < 5e-4
    u = np.array([0.0, cam.width - 1.0])
    assert fit.at(u, np.full(2, cam.cy), cam.cx, cam.cy) == pytest.approx(
        true.at(u, np.full(2, cam.cy), cam.cx, cam.cy), abs=0.04)
    # One round alone reads short (the sub-pixel step's pull towards whole rows): what the iterations are for.
    once, _ = _measure(true, iterations=1)
    assert abs(once.slope_u - true.slope_u) > abs(fit.slope_u - true.slope_u)


def test_integer_shift_on_a_textured_pair():
    rng = np.random.default_rng(3)
    left = cv2.GaussianBlur(rng.integers(0, 256, (120, 200)).astype(np.uint8), (5, 5), 1.2)
    right = np.roll(left, 1, axis=0)  # right(v + 1) = left(v)
    u = rng.uniform(20, 180, 200)
    vv = rng.integers(15, 105, 200).astype(float)
    dv, ok = row_offsets(left, right, u, vv, u)
    assert ok.mean() > 0.9
    assert abs(np.mean(dv[ok]) - 1.0) < 0.01 and np.abs(dv[ok] - 1.0).max() < 0.1


def test_bad_input_raises():
    with pytest.raises(VslamError):
        row_offsets(np.zeros((10, 10), np.uint8), np.zeros((10, 11), np.uint8), np.zeros(1), np.zeros(1), np.zeros(1))
    with pytest.raises(VslamError):
        fit_row_alignment(np.zeros(3), np.zeros(3), np.zeros(3), 0.0, 0.0)
