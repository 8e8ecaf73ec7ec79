"""scripts/clip_views.py: views of the built-in sample reopened by vslam.datasets give the source's frames, ground truth
re-based on the view's first frame (T_0^-1 T_k, closed form), increasing timestamps; frame lists and transforms."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from vslam.datasets import open_sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import clip_views  # noqa: E402

SAMPLE = ROOT / "sequences" / "sample"


@pytest.fixture(scope="module")
def sample():
    """The built-in sample with its ground truth."""
    seq = open_sequence(SAMPLE)
    assert seq.ground_truth is not None and len(seq.ground_truth) == len(seq)
    return seq


def _check_view(src, view_dir: Path, frames: np.ndarray) -> None:
    """The view at view_dir holds exactly src's `frames`: images, re-based ground truth, increasing times."""
    view = open_sequence(view_dir)
    assert len(view) == len(frames)
    for k, i in enumerate(frames):
        a, b = view[k], src[int(i)]
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)
    P = src.ground_truth.poses
    expected = np.linalg.inv(P[frames[0]]) @ P[frames]  # closed form: T_0^-1 T_k
    assert view.ground_truth is not None
    np.testing.assert_allclose(view.ground_truth.poses, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(view.ground_truth.poses[0], np.eye(4), atol=1e-12)
    t = view.timestamps()
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert view.camera.fx == pytest.approx(src.camera.fx) and view.camera.baseline == pytest.approx(src.camera.baseline)


def test_every_second_frame(sample, tmp_path):
    frames = np.arange(3, 25, 2)
    sdir = clip_views.write_view(sample, tmp_path / "v", frames)
    assert sdir == tmp_path / "v" / "sequences" / "00"
    _check_view(sample, sdir, frames)
    # Untransformed frames of a rectified clip are links to the clip's own files.
    assert (sdir / "image_0" / "000000.png").is_symlink()


def test_reversed_playback(sample, tmp_path):
    frames = np.arange(15, 2, -1)
    sdir = clip_views.write_view(sample, tmp_path / "v", frames)
    _check_view(sample, sdir, frames)
    # The sample moves forward, so reversed playback must move backwards along the view's own z axis.
    gt = open_sequence(sdir).ground_truth
    assert gt.poses[-1, 2, 3] < -0.5


def test_brightness_transform_is_applied_and_seeded(sample, tmp_path):
    frames = np.array([0, 5])
    sdir = clip_views.write_view(sample, tmp_path / "v", frames, clip_views.brightness_noise(0.5, 0.0))
    view = open_sequence(sdir)
    assert not (sdir / "image_0" / "000000.png").is_symlink()
    for k, i in enumerate(frames):
        expected = np.clip(np.rint(sample[int(i)].left.astype(np.float64) * 0.5), 0, 255).astype(np.uint8)
        np.testing.assert_array_equal(view[k].left, expected)
    noisy = clip_views.brightness_noise(1.0, 2.0, seed=3)
    img = sample[0].left
    np.testing.assert_array_equal(noisy(img, 1, "left"), noisy(img, 1, "left"))
    assert not np.array_equal(noisy(img, 1, "left"), noisy(img, 2, "left"))
    assert not np.array_equal(noisy(img, 1, "left"), noisy(img, 1, "right"))
    d = noisy(img, 1, "left").astype(float) - img
    assert 1.5 < d[(img > 10) & (img < 245)].std() < 2.5


def test_cached_view_is_reused_only_when_unchanged(sample, tmp_path):
    out = tmp_path / "v"
    clip_views.write_view_cached(sample, out, [0, 2, 4])
    marker = out / "sequences" / "00" / "marker"
    marker.write_text("x")
    clip_views.write_view_cached(sample, out, [0, 2, 4])
    assert marker.exists()  # same frames: not rewritten
    sdir = clip_views.write_view_cached(sample, out, [0, 3, 6])
    assert not marker.exists()  # other frames: rewritten
    _check_view(sample, sdir, np.array([0, 3, 6]))
    marker.write_text("x")
    clip_views.write_view_cached(sample, out, [0, 3, 6], clip_views.brightness_noise(0.5, 0.0), key={"gain": 0.5})
    assert not marker.exists()  # a transform: rewritten
    marker.write_text("x")
    clip_views.write_view_cached(sample, out, [0, 3, 6], clip_views.brightness_noise(0.5, 0.0), key={"gain": 0.5})
    assert marker.exists()
    clip_views.write_view_cached(sample, out, [0, 3, 6], clip_views.brightness_noise(0.6, 0.0), key={"gain": 0.6})
    assert not marker.exists()


def test_forward_backward_laps():
    np.testing.assert_array_equal(clip_views.forward_backward_laps(4, 1), [0, 1, 2, 3])
    np.testing.assert_array_equal(clip_views.forward_backward_laps(4, 2), [0, 1, 2, 3, 2, 1, 0])
    np.testing.assert_array_equal(clip_views.forward_backward_laps(4, 3), [0, 1, 2, 3, 2, 1, 0, 1, 2, 3])
    laps = clip_views.forward_backward_laps(5, 4)
    assert len(laps) == 5 + 3 * 4 and np.all(np.abs(np.diff(laps)) == 1)


def test_laps_view_has_increasing_times_and_rebased_truth(sample, tmp_path):
    frames = clip_views.forward_backward_laps(6, 3) + 10
    sdir = clip_views.write_view(sample, tmp_path / "v", frames)
    _check_view(sample, sdir, frames)
