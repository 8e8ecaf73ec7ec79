"""The synthetic sample: renderer geometry (disparity, depth, projection), ground-truth files, determinism, loop."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import make_pose, se3_inverse
from vslam.geometry.so3 import so3_exp
from vslam.simulation import (
    Scene,
    Texture,
    build_city_block,
    drive_loop,
    make_plane,
    render_stereo,
    render_view,
)
from vslam.simulation.texture import object_texture
from vslam.simulation.trajectory import loop_path, path_length
from vslam.trajectory import read_kitti

ROOT = Path(__file__).resolve().parents[1]
CAM = StereoCamera(384.0, 384.0, 319.5, 99.5, 0.54, 640, 200)


def _load_make_sample():
    spec = importlib.util.spec_from_file_location("make_sample", ROOT / "scripts" / "make_sample.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def city() -> Scene:
    return build_city_block(0)


def _stereo_orb(left: np.ndarray, right: np.ndarray, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Left keypoints (M, 2) and their right matches (M, 2): same row +-1.5 px, positive disparity, ratio test."""
    orb = cv2.ORB_create(n)
    kl, dl = orb.detectAndCompute(left, None)
    kr, dr = orb.detectAndCompute(right, None)
    pl = np.array([k.pt for k in kl])
    pr = np.array([k.pt for k in kr])
    disp = pl[:, None, 0] - pr[None, :, 0]
    allowed = (np.abs(pl[:, None, 1] - pr[None, :, 1]) <= 1.5) & (disp > 0.5) & (disp < 200)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dl, dr, k=2, mask=allowed.astype(np.uint8))
    keep = [(m[0].queryIdx, m[0].trainIdx) for m in pairs
            if m and m[0].distance < 50 and (len(m) == 1 or m[0].distance < 0.8 * m[1].distance)]
    i, j = np.array(keep).T
    return pl[i], pr[j]


def test_fronto_parallel_plane_disparity_equals_fx_b_over_z():
    z = 9.3  # disparity 22.297 px: not an integer, so pixel-locked errors would show
    rng = np.random.default_rng(5)
    tex = Texture.from_image(object_texture(rng, 30.0, 12.0, 0.02), 0.02)
    # u = +x, v = -y in the camera frame: normal u x v = -z faces the camera.
    plane = make_plane([-15.0, 6.0, z], [30.0, 0, 0], [0, -12.0, 0], tex, shade=1.0)
    scene = Scene([plane])
    left, right, view = render_stereo(scene, CAM, np.eye(4), noise_sigma=1.0, rng=np.random.default_rng(1))
    assert np.allclose(view.depth, z, rtol=1e-5)
    pl, pr = _stereo_orb(left, right)
    d = pl[:, 0] - pr[:, 0]
    assert len(d) > 300
    assert abs(np.median(d) - CAM.bf / z) < 0.5
    assert np.mean(np.abs(d - CAM.bf / z) < 1.0) > 0.9


def test_depth_map_lies_on_a_tilted_plane():
    # A plane through (0, 0, 10) with normal tilted 35 deg about the camera y axis; depth must satisfy n.X = n.p0.
    R = so3_exp(np.array([0.0, np.deg2rad(35.0), 0.0]))
    u, v = R @ np.array([1.0, 0, 0]), R @ np.array([0, -1.0, 0])
    origin = np.array([0.0, 0.0, 10.0]) - 20 * u - 10 * v
    tex = Texture.from_image(object_texture(np.random.default_rng(2), 40.0, 20.0, 0.05), 0.05)
    plane = make_plane(origin, 40 * u, 20 * v, tex)
    view = render_view(Scene([plane]), CAM, np.eye(4))
    hit = np.isfinite(view.depth)
    assert hit.mean() > 0.9
    vv, uu = np.nonzero(hit)
    X = CAM.backproject(np.column_stack([uu, vv]).astype(float), view.depth[hit])
    residual = X @ plane.normal - plane.normal @ plane.origin
    assert np.max(np.abs(residual)) < 2e-3 * np.max(X[:, 2])


def test_projected_point_lands_on_rendered_marker():
    """Dots drawn in a texture appear exactly where StereoCamera.project_stereo puts their 3-D points."""
    texel, size = 0.01, (6.0, 4.0)
    img = np.zeros((int(size[1] / texel), int(size[0] / texel)), np.float32)
    dots = [(1.0, 1.0), (3.0, 1.7), (5.0, 2.3), (1.5, 2.2), (4.5, 0.8)]  # plane coordinates (s, r) in metres
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    for s, r in dots:  # texel j is centred at (j + 0.5) * texel
        img += 255 * np.exp(-(((xx + 0.5) * texel - s) ** 2 + ((yy + 0.5) * texel - r) ** 2) / (2 * 0.04 ** 2))
    tex = Texture.from_image(img, texel)
    # A wall in a z-up scene frame, seen by a camera that is rotated and translated in all axes.
    plane = make_plane([3.0, 8.5, 3.0], [-6.0, -0.5, 0.0], [0.0, 0.0, -4.0], tex, shade=1.0)  # faces south
    R_level = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]).T  # columns: camera x east, y down, z north
    T_s_c = make_pose(R_level @ so3_exp(np.array([0.04, -0.06, 0.03])), np.array([0.3, 0.2, 1.6]))
    left, right, _ = render_stereo(Scene([plane]), CAM, T_s_c, noise_sigma=0.0)
    T_c_s = se3_inverse(T_s_c)
    for s, r in dots:
        p_s = plane.origin + s * plane.u_axis + r * plane.v_axis
        p_c = T_c_s[:3, :3] @ p_s + T_c_s[:3, 3]
        ul, vl, ur = CAM.project_stereo(p_c[None])[0]
        assert 10 < ur < ul < CAM.width - 10 and 10 < vl < CAM.height - 10  # the test's own set-up
        for img_, u_expected in ((left, ul), (right, ur)):
            u0, v0 = int(round(u_expected)), int(round(vl))
            win = img_[v0 - 6:v0 + 7, u0 - 6:u0 + 7].astype(float)
            w = np.clip(win - 3.0, 0, None)  # drop the dark background
            wy, wx = np.mgrid[v0 - 6:v0 + 7, u0 - 6:u0 + 7]
            assert w.sum() > 500
            assert abs((w * wx).sum() / w.sum() - u_expected) < 0.15
            assert abs((w * wy).sum() / w.sum() - vl) < 0.15


def test_rendering_is_deterministic_for_a_seed(city):
    _, poses = drive_loop(city.layout, 50)
    small = StereoCamera(96.0, 96.0, 79.5, 29.5, 0.54, 160, 60)
    a = render_stereo(city, small, poses[7], 1.0, np.random.default_rng([0, 7]))
    again = build_city_block(0)
    b = render_stereo(again, small, poses[7], 1.0, np.random.default_rng([0, 7]))
    other = render_stereo(build_city_block(1), small, poses[7], 1.0, np.random.default_rng([0, 7]))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.mean(np.abs(a[0].astype(int) - other[0].astype(int))) > 5


def test_make_sample_writes_kitti_layout(tmp_path):
    make_sample = _load_make_sample()
    out = tmp_path / "sample"
    assert make_sample.main(["-o", str(out), "--frames", "12", "--width", "160", "--height", "64"]) == 0
    seq = out / "sequences" / "00"
    left = sorted((seq / "image_0").glob("*.png"))
    right = sorted((seq / "image_1").glob("*.png"))
    assert [p.name for p in left] == [f"{i:06d}.png" for i in range(12)] == [p.name for p in right]
    img = cv2.imread(str(left[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (64, 160) and img.dtype == np.uint8
    calib = {}
    for line in (seq / "calib.txt").read_text().splitlines():
        key, vals = line.split(":")
        calib[key] = np.array(vals.split(), float)
    assert set(calib) == {"P0", "P1"} and all(len(v) == 12 for v in calib.values())
    fx = calib["P0"][0]
    assert fx == pytest.approx(96.0)
    assert -calib["P1"][3] / fx == pytest.approx(0.54)
    times = np.loadtxt(seq / "times.txt")
    assert np.allclose(times, np.arange(12) * 0.1)
    rows = np.loadtxt(out / "poses" / "00.txt")
    assert rows.shape == (12, 12)
    gt = read_kitti(out / "poses" / "00.txt")
    assert np.array_equal(gt.poses[0], np.eye(4))
    # KITTI convention: the camera drives along its +z; y points down, so a flat road keeps y ~ 0.
    assert gt.positions[1, 2] > 0.5 and abs(gt.positions[1, 0]) < 0.05 * gt.positions[1, 2]
    assert np.all(np.abs(gt.positions[:, 1]) < 0.1)
    assert np.allclose(np.linalg.det(gt.rotations), 1.0)
    # Same arguments, same bytes.
    out2 = tmp_path / "again"
    make_sample.main(["-o", str(out2), "--frames", "12", "--width", "160", "--height", "64"])
    for p in sorted(out.rglob("*")):
        if p.is_file():
            assert p.read_bytes() == (out2 / p.relative_to(out)).read_bytes(), p


def test_trajectory_closes_a_loop_and_stays_on_the_road(city):
    times, poses = drive_loop(city.layout, 200)
    xy = poses[:, :2, 3]
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(times)
    assert 5.0 < speed.min() and speed.max() < 8.5
    assert path_length(loop_path(city.layout)) == pytest.approx(131.4, abs=1.0)
    # Revisit: late frames come back within 0.4 m and 3 deg of heading of the first frame.
    dist = np.linalg.norm(xy - xy[0], axis=1)
    late = np.arange(len(xy)) > len(xy) // 2
    k = np.argmin(np.where(late, dist, np.inf))
    assert dist[k] < 0.4
    cos_heading = poses[k, :3, 2] @ poses[0, :3, 2]
    assert cos_heading > np.cos(np.deg2rad(3.0))
    # Clearance: the path keeps >= 1.5 m from every object footprint and stays between the facade rings.
    for x0, y0, x1, y1 in city.objects:
        dx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0)
        dy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0)
        assert np.min(np.hypot(dx, dy)) > 1.5
    lay = city.layout
    inner = np.maximum(np.abs(xy[:, 0]) - lay.inner_half_x, np.abs(xy[:, 1]) - lay.inner_half_y)
    outer = np.maximum(np.abs(xy[:, 0]) - lay.outer_half[0], np.abs(xy[:, 1]) - lay.outer_half[1])
    assert inner.min() > 3.0 and outer.max() < -2.5


def test_sample_world_gives_many_consistent_stereo_orb_matches(city):
    """On frames of the sample, most ORB stereo matches agree with the renderer's depth map."""
    _, poses = drive_loop(city.layout, 200)
    for i in (0, 70, 140):
        left, right, view = render_stereo(city, CAM, poses[i])
        pl, pr = _stereo_orb(left, right)
        d = pl[:, 0] - pr[:, 0]
        z_true = view.depth[np.rint(pl[:, 1]).astype(int), np.rint(pl[:, 0]).astype(int)]
        good = np.abs(d - CAM.bf / z_true) < 1.0
        assert good.sum() > 400 and good.mean() > 0.8
        rel = np.abs(CAM.bf / d[good] - z_true[good]) / z_true[good]
        assert np.median(rel) < 0.05


def test_committed_sample_matches_the_generator(city):
    """If sequences/sample exists, its images are what the generator renders now (not stale)."""
    root = ROOT / "sequences" / "sample"
    meta_path = root / "generation.json"
    if not meta_path.is_file():
        pytest.skip("sequences/sample not generated (run: python scripts/make_sample.py -o sequences/sample)")
    import json

    meta = json.loads(meta_path.read_text())
    if meta["seed"] != 0:
        pytest.skip("sample was generated with a non-default seed")
    cam = StereoCamera(**meta["camera"])
    _, poses = drive_loop(city.layout, meta["frames"], meta["rate_hz"], meta["overlap_m"])
    for i in (0, meta["frames"] // 2):
        left, right, _ = render_stereo(city, cam, poses[i], meta["noise_sigma"], np.random.default_rng([0, i]),
                                       meta["supersample"])
        stored = cv2.imread(str(root / "sequences" / "00" / "image_0" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        # Allow for OpenCV/numpy version differences in anti-aliased drawing, not for a different world.
        assert np.mean(np.abs(stored.astype(int) - left.astype(int))) < 1.0
