"""Distances from points to the scene's true surfaces (its finite textured rectangles): the oracle for anything
reconstructed from the renderer's images (dense meshes, map points)."""

from __future__ import annotations

import numpy as np

from vslam.simulation.scene import Scene


def distance_to_surfaces(scene: Scene, points_s: np.ndarray, chunk: int = 20000) -> np.ndarray:
    """Euclidean distance (N,) in metres from each point (N, 3), scene frame, to the nearest of the scene's planes
    (each a rectangle origin + [0, size_u] u + [0, size_v] v: the closest point is the clamped projection)."""
    a = scene.arrays
    o, u, v, size = a["origin"], a["u"], a["v"], a["size"]
    pts = np.asarray(points_s, dtype=np.float64)
    out = np.empty(len(pts))
    for s in range(0, len(pts), chunk):
        d = pts[s:s + chunk, None, :] - o[None]  # (n, P, 3)
        su = np.clip(np.einsum("npi,pi->np", d, u), 0.0, size[:, 0])
        sv = np.clip(np.einsum("npi,pi->np", d, v), 0.0, size[:, 1])
        closest = o[None] + su[..., None] * u[None] + sv[..., None] * v[None]
        out[s:s + chunk] = np.sqrt(np.min(np.sum((pts[s:s + chunk, None, :] - closest) ** 2, axis=2), axis=1))
    return out


def sample_scene_pose(n_frames: int = 200, seed: int = 0, overlap: float = 12.0, rate_hz: float = 10.0
                      ) -> tuple[Scene, np.ndarray]:
    """The built-in sample's scene and its first camera pose T_s_c0 (4x4; the sample's world is that camera's
    frame, so p_s = T_s_c0 p_w), as scripts/make_sample.py made them with these parameters."""
    from vslam.simulation.scene import build_city_block
    from vslam.simulation.trajectory import drive_loop

    scene = build_city_block(seed)
    _, poses_s = drive_loop(scene.layout, n_frames, rate_hz, overlap)
    return scene, poses_s[0]
