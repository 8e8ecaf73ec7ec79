"""`vslam mesh RUN_DIR` (and `vslam run --dense`): the keyframes of a finished run re-read from its sequence, a
dense depth per keyframe, fused with the run's final keyframe poses; writes mesh.ply, dense_points.ply, dense.json
and mesh_view.png into the run folder."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from vslam.dense.disparity import DenseStereo
from vslam.dense.fusion import TsdfFusion
from vslam.dense.params import DenseParams
from vslam.errors import VslamError

MESH_FILES = ("mesh.ply", "dense_points.ply", "dense.json", "mesh_view.png")


def open_run_sequence(summary: dict, run_dir: Path, path: str | Path | None = None):
    """The run's sequence (the path recorded in summary.json unless `path` is given), checked to have the run's
    camera; VslamError naming the fix otherwise."""
    from vslam.datasets import open_sequence

    info = summary.get("sequence") or {}
    where = path or info.get("path")
    if where is None:
        raise VslamError(f"{run_dir / 'summary.json'}: records no sequence path (a run of an older vslam); pass the "
                         "sequence with --sequence PATH")
    if not Path(where).is_dir():
        raise VslamError(f"{where}: the run's sequence folder is not there (moved?); pass it with --sequence PATH")
    seq = open_sequence(where, fmt=info.get("format") if path is None else None)
    cam = info.get("camera")
    if cam:
        mine = seq.camera.to_dict()
        if any(abs(float(mine[k]) - float(cam[k])) > 1e-6 * max(1.0, abs(float(cam[k]))) for k in cam):
            raise VslamError(f"{where}: its camera {mine} is not the run's {cam} (summary.json); pass the sequence "
                             "the run was made from with --sequence PATH")
    return seq


def mesh_run(run_dir: str | Path, seq=None, params: DenseParams | None = None, progress: bool = True,
             sequence_path: str | Path | None = None) -> dict[str, Path]:
    """Dense mesh of the run in `run_dir` (`seq`: its sequence if already open); returns the written paths."""
    from vslam.outputs import atomic_output, write_json_atomic
    from vslam.viz.run_files import read_run

    params = params or DenseParams()
    out = Path(run_dir)
    run = read_run(out, with_map=False)
    if len(run.keyframe_poses) == 0:
        raise VslamError(f"{out / 'keyframes.g2o'}: the run has no keyframe poses; run `vslam run` to the end first")
    if seq is None:
        seq = open_run_sequence(run.summary, out, sequence_path)
    offset = float(run.summary.get("disparity_offset", {}).get("delta_px", 0.0) or 0.0)
    stride = max(1, int(params.keyframe_stride))
    frames = run.keyframe_frames[::stride]
    poses = run.keyframe_poses[::stride]
    stereo = DenseStereo(params)
    fusion = TsdfFusion(seq.camera, params)
    t0 = time.perf_counter()
    it = zip(frames, poses)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=len(frames), unit="keyframe", desc="vslam mesh", file=sys.stderr, dynamic_ncols=True)
    n_depth = 0
    for i, T in it:
        frame = seq[int(i)]
        depth = stereo.depth(frame.left, frame.right, seq.camera, offset)
        n_depth += int(np.count_nonzero(depth))
        fusion.integrate(frame.left, depth, T)
    mesh = fusion.mesh()
    cloud = fusion.points()
    seconds = time.perf_counter() - t0
    import open3d as o3d

    paths: dict[str, Path] = {}
    if len(mesh.vertices) == 0:
        raise VslamError(f"{seq.path}: no dense depth survived the left-right check in {len(frames)} keyframes; "
                         "check the calibration (rectified pair?) or lower dense.min_disparity_px")
    with atomic_output(out / "mesh.ply") as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
            raise VslamError(f"{out / 'mesh.ply'}: Open3D could not write the mesh")
    paths["mesh"] = out / "mesh.ply"
    with atomic_output(out / "dense_points.ply") as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False, compressed=False):
            raise VslamError(f"{out / 'dense_points.ply'}: Open3D could not write the point cloud")
    paths["dense_points"] = out / "dense_points.ply"
    from vslam.dense.mesh_view import write_mesh_picture

    v = np.asarray(mesh.vertices)
    with atomic_output(out / "mesh_view.png") as tmp:
        write_mesh_picture(tmp, v, np.asarray(mesh.vertex_colors), np.asarray(mesh.vertex_normals), poses,
                           params.voxel_m, f"dense mesh: {len(v)} vertices from {len(frames)} keyframes")
    paths["mesh_view"] = out / "mesh_view.png"
    stats = {"keyframes": len(frames), "matcher": "OpenCV StereoSGBM (3-way) + left-right check",
             "vertices": len(v), "triangles": len(mesh.triangles), "dense_points": len(cloud.points),
             "depth_pixels_fused": n_depth, "disparity_offset_px": offset, "voxel_m": params.voxel_m,
             "seconds": round(seconds, 3), "seconds_per_keyframe": round(seconds / max(len(frames), 1), 4),
             "params": {k: getattr(params, k) for k in params.__dataclass_fields__}}
    paths["dense"] = write_json_atomic(out / "dense.json", stats)
    return paths
