"""Dense mesh: left-right consistency (closed form), SGBM depth against the renderer's exact depth, and `vslam mesh`
on a sample run whose mesh vertices must lie on the scene's true surfaces (median within 5 cm)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from vslam.dense.disparity import DenseStereo, left_right_consistent
from vslam.dense.params import DenseParams


def test_left_right_check_keeps_only_agreeing_disparities():
    h, w = 4, 20
    d_left = np.full((h, w), 5.0, np.float32)
    d_right = np.full((h, w), 5.0, np.float32)
    d_right[1, :] = 7.5  # row 1: the right image disagrees by 2.5 px
    d_right[2, 3] = 5.8  # within 1 px: kept
    out = left_right_consistent(d_left, d_right, 1.0)
    assert np.all(np.isnan(out[:, :5]))  # u - d < 0: no partner column
    assert np.all(np.isnan(out[1]))
    np.testing.assert_array_equal(out[[0, 2, 3], 5:], 5.0)
    d_left[3, 10] = -1.0  # SGBM's invalid marker
    assert np.isnan(left_right_consistent(d_left, d_right, 1.0)[3, 10])


def test_sgbm_depth_matches_the_renderers_depth():
    from vslam.datasets import open_sequence
    from vslam.simulation import render_view
    from vslam.simulation.surfaces import sample_scene_pose
    from tests.conftest import ROOT

    seq = open_sequence(ROOT / "sequences" / "sample")
    scene, T_s_c0 = sample_scene_pose()
    k = 30
    frame = seq[k]
    true = render_view(scene, seq.camera, T_s_c0 @ seq.ground_truth.poses[k]).depth
    z = DenseStereo(DenseParams()).depth(frame.left, frame.right, seq.camera)
    ok = (z > 0) & np.isfinite(true)
    assert ok.mean() > 0.3  # most of the road and facades get a depth
    rel = np.abs(z[ok] - true[ok]) / true[ok]
    assert np.median(rel) < 0.01  # 1 % median depth error (0.25 px at ~20 px disparity)
    assert np.mean(rel < 0.05) > 0.9


def test_mesh_of_a_sample_run_lies_on_the_true_surfaces(sample_run_40, tmp_path, capsys):
    import open3d as o3d

    from vslam.cli import main
    from vslam.simulation.surfaces import distance_to_surfaces, sample_scene_pose

    run = tmp_path / "run"
    shutil.copytree(sample_run_40[1].out_dir, run)
    assert main(["mesh", str(run), "--no-progress"]) == 0
    assert "keyframes fused" in capsys.readouterr().out
    mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
    v = np.asarray(mesh.vertices)
    assert len(v) > 10000 and len(mesh.triangles) > 10000 and mesh.has_vertex_colors()
    cloud = o3d.io.read_point_cloud(str(run / "dense_points.ply"))
    assert len(cloud.points) > 10000 and cloud.has_colors()
    scene, T_s_c0 = sample_scene_pose()  # the sample's world is its first camera: p_s = T_s_c0 p_w
    sub = v[np.random.default_rng(0).choice(len(v), min(len(v), 20000), replace=False)]
    d = distance_to_surfaces(scene, sub @ T_s_c0[:3, :3].T + T_s_c0[:3, 3])
    assert np.median(d) <= 0.05
    # The oracle can fail: the same vertices 20 cm to the right of and below where they are (off the road, off the
    # walls beside it) are not on the surfaces.
    shifted = distance_to_surfaces(scene, (sub + [0.2, 0.2, 0]) @ T_s_c0[:3, :3].T + T_s_c0[:3, 3])
    print(f"median vertex-to-surface distance {np.median(d):.4f} m, shifted {np.median(shifted):.4f} m")
    assert np.median(shifted) > 0.1
    stats = json.loads((run / "dense.json").read_text())
    assert stats["keyframes"] == json.loads((run / "summary.json").read_text())["keyframes"]
    assert "Dense mesh" in (run / "report.html").read_text()  # the report was rebuilt with the picture


def test_mesh_names_a_missing_sequence(sample_run_40, tmp_path, capsys):
    from vslam.cli import main

    run = tmp_path / "run"
    shutil.copytree(sample_run_40[1].out_dir, run)
    summary = json.loads((run / "summary.json").read_text())
    summary["sequence"]["path"] = str(tmp_path / "moved")
    (run / "summary.json").write_text(json.dumps(summary))
    assert main(["mesh", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "moved" in err and "--sequence" in err
    assert main(["mesh", str(tmp_path / "none")]) == 2


@pytest.mark.parametrize("bad", ["--voxel=0", "--stride=0"])
def test_mesh_options_are_checked(sample_run_40, bad, capsys):
    from vslam.cli import main

    assert main(["mesh", str(sample_run_40[1].out_dir), bad]) == 2
    assert "give a positive" in capsys.readouterr().err
