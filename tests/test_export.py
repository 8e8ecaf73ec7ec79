"""Export layer: PLY through Open3D and COLMAP models through pycolmap round-trip unchanged, and the COLMAP model
carries each point's mean reprojection error (checked against pycolmap and an independent projection)."""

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


def _body(path) -> bytes:
    """A PLY file's bytes after its header."""
    data = path.read_bytes()
    return data[data.index(b"end_header\n") + len(b"end_header\n"):]


@pytest.mark.parametrize("kind", ["uint8", "float", "none"])
def test_ply_bytes_equal_open3d_writer_and_its_files_read_back(tmp_path, kind):
    import open3d as o3d

    rng = np.random.default_rng(1)
    pts = rng.normal(size=(257, 3)) * 30.0
    cols = {"uint8": rng.integers(0, 256, size=(257, 3), dtype=np.uint8),
            "float": rng.random((257, 3)), "none": None}[kind]
    ours = write_ply(tmp_path / "ours.ply", pts, cols)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if cols is not None:
        unit = cols / 255.0 if cols.dtype == np.uint8 else cols
        cloud.colors = o3d.utility.Vector3dVector(unit)
    theirs = tmp_path / "theirs.ply"
    assert o3d.io.write_point_cloud(str(theirs), cloud, write_ascii=False, compressed=False)
    assert _body(ours) == _body(theirs)  # the same vertex records as Open3D's own writer, to the byte
    for path in (ours, theirs):  # Open3D's file goes through the numpy reader too (same layout)
        back, back_cols = read_ply(path)
        np.testing.assert_array_equal(back, pts)
        assert (back_cols is None) == (cols is None)
    ascii_path = tmp_path / "ascii.ply"  # another layout: read through Open3D
    assert o3d.io.write_point_cloud(str(ascii_path), cloud, write_ascii=True)
    back, _ = read_ply(ascii_path)
    np.testing.assert_allclose(back, pts, atol=1e-3)  # Open3D writes ASCII to 6 significant digits


def test_truncated_ply_names_the_file(tmp_path):
    path = write_ply(tmp_path / "t.ply", np.ones((10, 3)))
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(VslamError, match="truncated"):
        read_ply(path)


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
    # The stored errors: exact observations reproject exactly (frames and intrinsics agree); untracked points have none.
    assert all(p.has_error() == (p.track.length() > 0) for p in rec.points3D.values())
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


def _independent_point_errors(rec) -> dict[int, float]:
    """point3D_id -> mean over its track of |observed - projected| px, projecting through the model as read: each
    image's cam_from_world matrix and the PINHOLE camera's (fx, fy, cx, cy), without pycolmap's projection."""
    ids = np.array(sorted(rec.points3D.keys()))
    pid, xyz, M, K, uv = [], [], [], [], []
    for i in ids:
        p3 = rec.points3D[int(i)]
        for el in p3.track.elements:
            image = rec.images[el.image_id]
            pid.append(i)
            xyz.append(p3.xyz)
            M.append(image.cam_from_world().matrix())
            K.append(rec.cameras[image.camera_id].params)
            uv.append(image.points2D[el.point2D_idx].xy)
    pid, xyz, M, K, uv = map(np.asarray, (pid, xyz, M, K, uv))
    p_c = np.einsum("lij,lj->li", M[:, :, :3], xyz) + M[:, :, 3]
    proj = np.c_[K[:, 0] * p_c[:, 0] / p_c[:, 2] + K[:, 2], K[:, 1] * p_c[:, 1] / p_c[:, 2] + K[:, 3]]
    err = np.linalg.norm(proj - uv, axis=1)
    return {int(i): float(err[pid == i].mean()) for i in ids if np.any(pid == i)}


@pytest.mark.parametrize("text", [False, True])
def test_colmap_points_carry_their_mean_reprojection_error(tmp_path, text):
    """With noisy observations and perturbed poses, each written point's error is the mean reprojection error of
    its track (independent projection of the model as read), pycolmap's compute_mean_reprojection_error() is their
    mean over points, and COLMAP's own update_point_3d_errors() changes nothing."""
    import pycolmap

    rng = np.random.default_rng(2)
    T_w_c, pts, obs = _synthetic_model(rng, n_images=8, n_points=400)
    obs[:, 2:] += rng.normal(scale=0.5, size=(len(obs), 2))  # ~0.63 px mean error per observation
    T_w_c = T_w_c @ se3_exp(np.c_[rng.normal(scale=2e-4, size=(len(T_w_c), 3)), rng.normal(scale=5e-3, size=(len(T_w_c), 3))])
    names = [f"{k:06d}.png" for k in range(len(T_w_c))]
    write_colmap_model(tmp_path, CAM, T_w_c, names, pts, obs, text=text)

    rec = pycolmap.Reconstruction(str(tmp_path))
    expected = _independent_point_errors(rec)
    assert len(expected) > 300
    stored = {i: p.error for i, p in rec.points3D.items()}
    assert all(not rec.points3D[i].has_error() for i in set(stored) - set(expected))  # untracked: no error
    np.testing.assert_allclose([stored[i] for i in expected], [expected[i] for i in expected], rtol=1e-9, atol=1e-9)
    mean = float(np.mean(list(expected.values())))
    assert 0.4 < mean < 2.0  # noise and pose error, not 0
    assert rec.compute_mean_reprojection_error() == pytest.approx(mean, rel=1e-9)
    rec.update_point_3d_errors()  # COLMAP's definition, computed by COLMAP
    np.testing.assert_allclose([rec.points3D[i].error for i in expected], [stored[i] for i in expected], rtol=1e-9)


def test_colmap_errors_of_untracked_and_behind_camera_points(tmp_path):
    """A point without observations has no error (skipped by the mean); one observed from behind its camera gets
    COLMAP's value (sqrt(DBL_MAX) over the track), the same as update_point_3d_errors()."""
    import pycolmap

    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, 2, 3] = 20.0  # second camera 20 m ahead: the point at z = 10 is behind it
    pts = np.array([[0.0, 0.0, 10.0], [1.0, 0.0, 8.0], [0.0, 1.0, 30.0]])
    uv = CAM.project(pts[:2])
    obs = np.array([
        [0, 0, uv[0, 0] + 3.0, uv[0, 1] + 4.0],  # point 0 in camera 0: 5 px off
        [0, 1, 100.0, 100.0],  # point 0 in camera 1, from behind
        [1, 0, uv[1, 0], uv[1, 1] + 1.0],  # point 1 in camera 0: 1 px off; point 2 seen by none
    ])
    write_colmap_model(tmp_path, CAM, T, ["a.png", "b.png"], pts, obs)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert not rec.points3D[3].has_error()
    assert rec.points3D[2].error == pytest.approx(1.0, abs=1e-9)
    big = np.sqrt(np.finfo(np.float64).max)
    assert rec.points3D[1].error == pytest.approx((5.0 + big) / 2, rel=1e-12)
    assert rec.compute_mean_reprojection_error() == pytest.approx((rec.points3D[1].error + 1.0) / 2, rel=1e-12)
    written = {i: p.error for i, p in rec.points3D.items() if p.has_error()}
    rec.update_point_3d_errors()
    for i, e in written.items():
        assert rec.points3D[i].error == pytest.approx(e, rel=1e-12)


@pytest.mark.slow
def test_run_colmap_model_carries_its_errors(s2_run):
    """`vslam run` on S2: the written model's images sit at the run's final keyframe poses (the vertices of its
    keyframes.g2o, read by GTSAM), and pycolmap reports the mean of the points' real reprojection errors under them
    (independent projection), not 0."""
    import gtsam
    import pycolmap

    _, s = s2_run
    rec = pycolmap.Reconstruction(str(s.out_dir / "colmap"))
    _, values = gtsam.readG2o(str(s.out_dir / "keyframes.g2o"), True)
    keys = sorted(values.keys())
    assert rec.num_images() == len(keys)
    for k, key in enumerate(keys):
        cfw = np.vstack([rec.images[k + 1].cam_from_world().matrix(), [0, 0, 0, 1]])
        np.testing.assert_allclose(np.linalg.inv(cfw), values.atPose3(key).matrix(), atol=1e-9)
    expected = _independent_point_errors(rec)
    assert len(expected) == rec.num_points3D() > 1000
    np.testing.assert_allclose([rec.points3D[i].error for i in expected], list(expected.values()), rtol=1e-9)
    mean = rec.compute_mean_reprojection_error()
    assert mean == pytest.approx(np.mean(list(expected.values())), rel=1e-9)
    assert 0.1 < mean < 1.5  # measured 0.86 px
