"""A 3-D recording of a run for the Rerun viewer (the optional extra `[viz]`: rerun-sdk).

Entities (world = the run's world frame, x right, y down, z forward of the first camera; timeline `frame`):
  world/camera                 Transform3D per frame (the loop-corrected pose T_w_c known then)
  world/camera/image           Pinhole (static) and the left image per frame (JPEG)
  world/camera/image/features  the frame's ORB features: tracked map-point inliers green, stereo-only blue, others grey
  world/trajectory             the trajectory so far (line strip)
  world/map/kf_NNNNNN          the map points each keyframe observes, logged at its frame
  world/loops                  loop edges between keyframe positions, when they close (kept green, rejected red at
                               the end)
  world/trajectory_corrected   the final, loop-corrected trajectory, at the last frame
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.errors import VslamError

INSTALL_HINT = "pip install 'vslam[viz]' (or: pip install rerun-sdk)"
INLIER, STEREO, OTHER = (40, 200, 60), (60, 130, 255), (170, 170, 170)
MAX_STRIP = 4000  # trajectory points per logged strip (subsampled beyond: the per-frame cost stays bounded)


def import_rerun():
    """The rerun module, or the user error saying how to install the extra."""
    try:
        import rerun as rr
    except ImportError:
        raise VslamError(f"--rerun needs the Rerun SDK, which is not installed: {INSTALL_HINT}") from None
    return rr


class RerunRecorder:
    """Logs a run frame by frame into a Rerun recording stream (a .rrd file, a spawned viewer, or both)."""

    def __init__(self, rec, rr):
        self.rec = rec
        self.rr = rr
        self._positions: list[np.ndarray] = []
        self._n_loops = 0
        self._started = False

    @classmethod
    def open(cls, path: str | Path | None, spawn: bool = False) -> "RerunRecorder":
        """A recorder writing to `path` (.rrd) and/or streaming to a spawned viewer."""
        rr = import_rerun()
        rec = rr.RecordingStream("vslam")
        sinks = []
        if path is not None:
            p = Path(path)
            if p.parent and not p.parent.exists():
                raise VslamError(f"{p}: its folder does not exist; create it or choose another --rerun file")
            sinks.append(rr.FileSink(str(p)))
        if spawn:
            rr.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        rec.set_sinks(*sinks)
        return cls(rec, rr)

    def start(self, camera) -> None:
        """Static parts: the world's axes convention and the camera's pinhole model."""
        rr = self.rr
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self.rec.log("world/camera/image", rr.Pinhole(focal_length=[camera.fx, camera.fy],
                                                      principal_point=[camera.cx, camera.cy],
                                                      width=camera.width, height=camera.height,
                                                      image_plane_distance=1.0), static=True)
        self._started = True

    def frame(self, index: int, timestamp: float, left: np.ndarray | None, pose: np.ndarray, tracked=None,
              res=None, mapping=None, closing=None) -> None:
        """Log frame `index`: camera pose T_w_c (4x4), left image and features, trajectory so far, the new
        keyframe's map points, loop edges closed since the last call."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(index))
        rec.set_time("time", duration=float(timestamp))
        rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        if left is not None:
            rec.log("world/camera/image", rr.Image(left).compress(jpeg_quality=80))
        if tracked is not None and len(tracked.features.uv):
            uv = tracked.features.uv
            colours = np.tile(np.array(OTHER, np.uint8), (len(uv), 1))
            colours[np.asarray(tracked.depth.valid, bool)] = STEREO
            colours[np.asarray(tracked.inlier_feat, np.int64)] = INLIER
            rec.log("world/camera/image/features", rr.Points2D(uv, colors=colours, radii=1.5))
        self._positions.append(pose[:3, 3].copy())
        pts = np.asarray(self._positions)
        step = max(1, len(pts) // MAX_STRIP)
        rec.log("world/trajectory", rr.LineStrips3D([pts[::step]], colors=[(30, 120, 220)]))
        if res is not None and res.is_keyframe and mapping is not None:
            ids = res.keyframe.point_ids
            ids = ids[ids >= 0]
            if len(ids):
                rec.log(f"world/map/kf_{res.keyframe.id:06d}",
                        rr.Points3D(mapping.points.pos[ids], colors=[(120, 120, 120)], radii=0.03))
        if closing is not None and len(closing.loops) > self._n_loops and mapping is not None:
            self._n_loops = len(closing.loops)
            kfs = mapping.log.keyframes
            seg = [[closing.keyframe_pose(c.i, kfs[c.i].pose)[:3, 3], closing.keyframe_pose(c.j, kfs[c.j].pose)[:3, 3]]
                   for c in closing.loops]
            rec.log("world/loops", rr.LineStrips3D(seg, colors=[(240, 190, 20)], radii=0.05))

    def finish(self, last_index: int, poses: np.ndarray, keyframe_positions: np.ndarray | None = None,
               loops: list[dict] | None = None, accept_weight: float = 0.5) -> None:
        """At the last frame: the final corrected trajectory (poses (N, 4, 4)), the loop edges coloured kept or
        rejected by their final weight; then flush."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(last_index))
        if len(poses):
            p = poses[:, :3, 3]
            step = max(1, len(p) // MAX_STRIP)
            rec.log("world/trajectory_corrected", rr.LineStrips3D([p[::step]], colors=[(20, 20, 20)]))
        if loops and keyframe_positions is not None and len(keyframe_positions):
            seg = [[keyframe_positions[lp["kf_i"]], keyframe_positions[lp["kf_j"]]] for lp in loops]
            col = [(40, 170, 40) if lp["weight"] >= accept_weight else (220, 40, 40) for lp in loops]
            rec.log("world/loops", rr.LineStrips3D(seg, colors=col, radii=0.05))
        rec.flush()

    def close(self) -> None:
        """Flush and end the recording (the .rrd file is complete afterwards)."""
        self.rec.flush()
        try:
            self.rec.disconnect()
        except Exception:  # noqa: BLE001 - disconnecting an already closed stream
            pass
