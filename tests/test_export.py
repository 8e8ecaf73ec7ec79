"""Export layer: PLY through Open3D and COLMAP models through pycolmap round-trip unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.errors import VslamError
from vslam.export import read_ply, write_colmap_model, write_ply
from vslam.geometry import StereoCamera, se3_exp, se3_inverse

CAM = StereoCamera(fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, baseline=0.53716, width=1241, height=376)


def test_ply_round_trip_points_and_colors(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * 20.0
    cols = rng.integers(0, 256, size=(500, 3), dtype=np.uint8)
    path = write_ply(tmp_path / "map.ply", pts, cols)
    cloud = o3d.io.read_point_cloud(str(path))  # plain Open3D, no vslam code on the read side
    np.testing.assert_array_equal(np.asarray(cloud.points), pts)
    np.testing.assert_allclose(np.asarray(cloud.colors) * 255.0, cols, atol=1e-9)
    back, back_cols = read_ply(path)
    np.testing.assert_array_equal(back, pts)
    assert back_cols is not None


def test_ply_without_colors_and_bad_input(tmp_path):
    pts = np.arange(30, dtype=np.float64).reshape(10, 3)
    back, cols = read_ply(write_ply(tmp_path / "a.ply", pts))
    np.testing.assert_array_equal(back, pts)
    assert cols is None
    with pytest.raises(VslamError):
        write_ply(tmp_path / "b.ply", np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(VslamError):
        write_ply(tmp_path / "c.ply", pts, colors=np.zeros((3, 3), np.uint8))


def _synthetic_model(rng: np.random.Generator, n_images: int = 6, n_points: int = 300):
    """Camera poses along a short path, world points in front of them, and their pixel observations."""
    xi = np.zeros((n_images, 6))
    xi[:, :3] = rng.normal(scale=0.05, size=(n_images, 3))
    xi[:, 3:] = np.c_[rng.normal(scale=0.3, size=n_images), np.zeros(n_images), np.arange(n_images) * 1.0]
    T_w_c = se3_exp(xi)
    pts = np.c_[rng.uniform(-15, 15, n_points), rng.uniform(-3, 3, n_points), rng.uniform(10, 40, n_points)]
    obs = []
    for k, T in enumerate(T_w_c):
        p_c = (se3_inverse(T) @ np.c_[pts, np.ones(n_points)].T).T[:, :3]
        uv = CAM.project(p_c)
        vis = (p_c[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < CAM.width) & (uv[:, 1] >= 0) & (uv[:, 1] < CAM.height)
        vis &= rng.random(n_points) < 0.8  # not every point in every image
        ids = np.flatnonzero(vis)
        rng.shuffle(ids)  # observations in arbitrary order
        obs.append(np.c_[ids, np.full(len(ids), k), uv[ids]])
    return T_w_c, pts, np.concatenate(obs)


@pytest.mark.parametrize("text", [False, True])
def test_colmap_model_round_trip(tmp_path, text):
    import pycolmap

    rng = np.random.default_rng(1)
    T_w_c, pts, obs = _synthetic_model(rng)
    names = [f"{k:06d}.png" for k in range(len(T_w_c))]
    cols = rng.integers(0, 256, size=(len(pts), 3), dtype=np.uint8)
    write_colmap_model(tmp_path, CAM, T_w_c, names, pts, obs, colors=cols, text=text)
    assert (tmp_path / ("images.txt" if text else "images.bin")).is_file()

    rec = pycolmap.Reconstruction(str(tmp_path))
    assert rec.num_images() == len(T_w_c) and rec.num_points3D() == len(pts)
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE"
    np.testing.assert_allclose(cam.params, [CAM.fx, CAM.fy, CAM.cx, CAM.cy])
    assert (cam.width, cam.height) == (CAM.width, CAM.height)
    for k in range(len(T_w_c)):
        image = rec.images[k + 1]
        assert image.name == names[k]
        cfw = np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]])
        np.testing.assert_allclose(np.linalg.inv(cfw), T_w_c[k], atol=1e-9)
        mine = obs[obs[:, 1] == k]
        xy = np.array([p.xy for p in image.points2D])
        np.testing.assert_allclose(xy, mine[:, 2:], atol=1e-9)
        np.testing.assert_array_equal([p.point3D_id for p in image.points2D], mine[:, 0].astype(int) + 1)
    for m in range(len(pts)):
        p3 = rec.points3D[m + 1]
        np.testing.assert_allclose(p3.xyz, pts[m], atol=1e-12)
        np.testing.assert_array_equal(p3.color, cols[m])
        assert p3.track.length() == int((obs[:, 0] == m).sum())
    # COLMAP's own projection of the points must reproduce the observations (frames and intrinsics agree).
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-6
    assert rec.compute_num_observations() == len(obs)


def test_colmap_model_rejects_bad_input(tmp_path):
    T = np.tile(np.eye(4), (2, 1, 1))
    pts = np.zeros((1, 3)) + [0, 0, 5]
    with pytest.raises(VslamError):
        write_colmap_model(tmp_path, CAM, T, ["a.png"], pts, np.zeros((0, 4)))  # one name for two poses
    with pytest.raises(VslamError):
        write_colmap_model(tmp_path, CAM, T, ["a.png", "b.png"], pts, np.array([[3, 0, 10.0, 10.0]]))
    with pytest.raises(VslamError):
        write_colmap_model(tmp_path, CAM, T, ["a.png", "b.png"], pts, np.array([[0, 5, 10.0, 10.0]]))
