"""A finished run's folder read back: frames.csv, summary.json, timing.json, config.yaml, the final trajectory, the
keyframe poses of keyframes.g2o and the map points of map.ply, for the run report and `vslam mesh`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.so3 import quat_to_rotmat


@dataclass
class RunFiles:
    """What a run folder holds, as arrays and dicts (poses T_w_c in the final, loop-corrected world)."""

    out_dir: Path
    frames: dict[str, np.ndarray]  # frames.csv columns
    summary: dict
    timing: dict
    config: dict
    positions: np.ndarray  # (N, 3) camera centres of trajectory.kitti.txt, metres
    poses: np.ndarray  # (N, 4, 4) T_w_c of every frame
    keyframe_poses: np.ndarray  # (K, 4, 4) T_w_kf of keyframes.g2o, in keyframe id order
    keyframe_frames: np.ndarray  # (K,) frame index of each keyframe
    map_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) map.ply, world, metres

    @property
    def accept_weight(self) -> float:
        """The robust weight at or above which a loop edge counts as kept (config loop.accept_weight)."""
        return float(self.config.get("loop", {}).get("accept_weight", 0.5))


def read_g2o_vertices(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Node ids (K,) and poses (K, 4, 4) of the VERTEX_SE3:QUAT lines of a g2o file (x y z qx qy qz qw), id order."""
    ids, rows = [], []
    for line in path.read_text().splitlines():
        if line.startswith("VERTEX_SE3:QUAT"):
            tok = line.split()
            ids.append(int(tok[1]))
            rows.append([float(v) for v in tok[2:9]])
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 4, 4))
    order = np.argsort(ids)
    r = np.asarray(rows)[order]
    T = np.tile(np.eye(4), (len(r), 1, 1))
    T[:, :3, :3] = quat_to_rotmat(r[:, 3:7])
    T[:, :3, 3] = r[:, :3]
    return np.asarray(ids)[order], T


def _require(path: Path) -> Path:
    """`path` if it is a file, else the user error naming it."""
    if not path.is_file():
        raise VslamError(f"{path}: not found; pass the output folder of a finished `vslam run` (it writes this file)")
    return path


def read_run(out_dir: str | Path, with_map: bool = True) -> RunFiles:
    """Read the run folder `out_dir` (VslamError naming a missing file); `with_map` also reads map.ply."""
    import yaml

    from vslam.outputs import read_frame_log
    from vslam.trajectory.io import read_kitti

    out = Path(out_dir)
    if not out.is_dir():
        raise VslamError(f"{out}: no such run folder; pass the -o folder of a `vslam run`")
    frames = read_frame_log(_require(out / "frames.csv"))
    summary = json.loads(_require(out / "summary.json").read_text())
    timing = json.loads((out / "timing.json").read_text()) if (out / "timing.json").is_file() else {}
    config = yaml.safe_load((out / "config.yaml").read_text()) if (out / "config.yaml").is_file() else {}
    traj = read_kitti(_require(out / "trajectory.kitti.txt"))
    ids, kf_poses = read_g2o_vertices(out / "keyframes.g2o") if (out / "keyframes.g2o").is_file() \
        else (np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    kf_frames = np.asarray(summary.get("keyframe_frames", []), np.int64)
    if len(kf_frames) != len(kf_poses):
        # Runs before summary.json listed them: the keyframe flags of frames.csv, in keyframe id order.
        kf_frames = frames["frame"][frames["keyframe"] > 0].astype(np.int64)[: len(kf_poses)]
    pts = np.zeros((0, 3))
    if with_map and (out / "map.ply").is_file():
        from vslam.export import read_ply

        pts = read_ply(out / "map.ply")[0]
    return RunFiles(out, frames, summary, timing, config or {}, traj.positions, traj.poses, kf_poses, kf_frames, pts)
