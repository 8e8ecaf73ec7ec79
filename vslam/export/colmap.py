"""COLMAP sparse models (cameras, rigs, frames, images, points3D) written through pycolmap, readable by COLMAP.

Numbering in the written model: camera_id 1 (PINHOLE, the rectified left camera), image_id = image index + 1,
point3D_id = point index + 1, and in each image the 2-D points keep the order of `observations`.

Each point's error is COLMAP's (`Reconstruction::UpdatePoint3DErrors`): the mean over its track of the distance in
pixels between the observation and the point projected through the written pose and camera; an observation behind
its camera (depth below machine epsilon) counts as sqrt(DBL_MAX), as in COLMAP, and a point without observations is
written with no error (-1), which `compute_mean_reprojection_error()` skips.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse


def _split_observations(observations, out_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point_id (L,), image_index (L,), uv (L, 2)) from an (L, 4) array or a 4-tuple of (L,) arrays."""
    if isinstance(observations, (tuple, list)) and len(observations) == 4:
        cols = [np.asarray(c).reshape(-1) for c in observations]
    else:
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != 4:
            raise VslamError(
                f"{out_dir}: observations must be an (L, 4) array of (point_id, image_index, u, v) "
                f"or a tuple of four (L,) arrays, got shape {obs.shape}"
            )
        cols = list(obs.T)
    if len({len(c) for c in cols}) != 1:
        raise VslamError(f"{out_dir}: the four observation arrays (point_id, image_index, u, v) differ in length")
    pid, img = (np.asarray(c) for c in cols[:2])
    if not (np.all(pid == np.round(pid)) and np.all(img == np.round(img))):
        raise VslamError(f"{out_dir}: observation point_id and image_index must be integers")
    uv = np.stack([np.asarray(cols[2], np.float64), np.asarray(cols[3], np.float64)], axis=1)
    return pid.astype(np.int64), img.astype(np.int64), uv


def reprojection_errors(
    camera: StereoCamera, poses_T_w_c: np.ndarray, points_w: np.ndarray, point_id: np.ndarray,
    image_index: np.ndarray, uv: np.ndarray,
) -> np.ndarray:
    """Distance (L,) in left-image px between each observation uv (L, 2) and its world point (M, 3, m) projected
    through the pinhole left camera at pose T_w_c (K, 4, 4); sqrt(DBL_MAX) where the point is behind the camera."""
    T_c_w = se3_inverse(np.asarray(poses_T_w_c, dtype=np.float64))[np.asarray(image_index, np.int64)]
    p_w = np.asarray(points_w, dtype=np.float64)[np.asarray(point_id, np.int64)]
    p_c = np.einsum("lij,lj->li", T_c_w[:, :3, :3], p_w) + T_c_w[:, :3, 3]
    front = p_c[:, 2] >= np.finfo(np.float64).eps
    err = np.full(len(p_c), np.sqrt(np.finfo(np.float64).max))
    if front.any():
        err[front] = np.linalg.norm(camera.project(p_c[front]) - np.asarray(uv, np.float64)[front], axis=1)
    return err


def write_colmap_model(
    out_dir: str | Path,
    camera: StereoCamera,
    poses_T_w_c: np.ndarray,
    image_names: Sequence[str],
    points_w: np.ndarray,
    observations,
    colors: np.ndarray | None = None,
    text: bool = False,
):
    """Write a COLMAP model of left-camera poses T_w_c (K, 4, 4), world points (M, 3) in metres and their
    observations (point_id, image_index, u, v in left-image pixels) into out_dir; returns the pycolmap.Reconstruction.

    Binary (cameras.bin, images.bin, ...) by default, the text format with `text=True`; colours (M, 3) uint8.
    Each point carries its mean reprojection error in px under these poses and camera (see the module docstring).
    """
    import pycolmap

    out_dir = Path(out_dir)
    T = np.asarray(poses_T_w_c, dtype=np.float64)
    names = [str(n) for n in image_names]
    pts = np.asarray(points_w, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise VslamError(f"{out_dir}: poses must have shape (K, 4, 4), got {T.shape}")
    if len(names) != len(T):
        raise VslamError(f"{out_dir}: {len(names)} image names for {len(T)} poses; give one name per pose")
    if len(set(names)) != len(names):
        raise VslamError(f"{out_dir}: image names must be unique (COLMAP identifies images by name)")
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise VslamError(f"{out_dir}: points must be a finite (M, 3) array, got shape {pts.shape}")
    rgb = np.zeros((len(pts), 3), np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8)
    if rgb.shape != pts.shape:
        raise VslamError(f"{out_dir}: colors must have shape {pts.shape} (uint8 RGB per point), got {rgb.shape}")
    pid, img, uv = _split_observations(observations, out_dir)
    if pid.size and (pid.min() < 0 or pid.max() >= len(pts)):
        raise VslamError(f"{out_dir}: observation point_id outside [0, {len(pts)})")
    if img.size and (img.min() < 0 or img.max() >= len(T)):
        raise VslamError(f"{out_dir}: observation image_index outside [0, {len(T)})")

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        camera_id=1,
        model="PINHOLE",
        width=int(camera.width),
        height=int(camera.height),
        params=[camera.fx, camera.fy, camera.cx, camera.cy],
    )
    rec.add_camera_with_trivial_rig(cam)

    # Group observations by image once (stable, so each image keeps the caller's order); the rank of an
    # observation inside its image is its COLMAP point2D_idx.
    order = np.argsort(img, kind="stable")
    starts = np.searchsorted(img[order], np.arange(len(T) + 1))
    point2d_idx = np.empty(len(img), np.int64)
    point2d_idx[order] = np.arange(len(img)) - np.repeat(starts[:-1], np.diff(starts))

    cam_from_world = se3_inverse(T)
    for k in range(len(T)):
        sel = order[starts[k] : starts[k + 1]]
        image = pycolmap.Image(name=names[k], keypoints=uv[sel], camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world[k, :3, :]))

    # COLMAP's point error: the mean over the track of the per-observation reprojection error; -1 is "no error".
    track_len = np.bincount(pid, minlength=len(pts))
    err_sum = np.bincount(pid, weights=reprojection_errors(camera, T, pts, pid, img, uv), minlength=len(pts))
    point_err = np.where(track_len > 0, err_sum / np.maximum(track_len, 1), -1.0)

    # pycolmap has no batch call for points; one Track per point, elements grouped by point with one sort.
    by_point = np.argsort(pid, kind="stable")
    pstarts = np.searchsorted(pid[by_point], np.arange(len(pts) + 1))
    for m in range(len(pts)):
        sel = by_point[pstarts[m] : pstarts[m + 1]]
        track = pycolmap.Track([pycolmap.TrackElement(int(img[s]) + 1, int(point2d_idx[s])) for s in sel])
        new_id = rec.add_point3D(pts[m], track, rgb[m])
        if new_id != m + 1:  # ids are sequential in a fresh model; the documented numbering relies on it
            raise RuntimeError(f"pycolmap gave point3D_id {new_id} to point {m}, expected {m + 1}")
        rec.points3D[new_id].error = float(point_err[m])

    out_dir.mkdir(parents=True, exist_ok=True)
    if text:
        rec.write_text(str(out_dir))
    else:
        rec.write_binary(str(out_dir))
    return rec
