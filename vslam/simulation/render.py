"""Vectorised ray casting of textured planes: grey image and z-depth map of a rectified stereo camera.

Pixel convention (OpenCV/KITTI): pixel (u, v) = (column, row) has its centre at integer coordinates, so a point
p_c in the camera frame appears at u = fx x/z + cx, v = fy y/z + cy, exactly as `StereoCamera.project` says.
Per pixel the ray d = ((u-cx)/fx, (v-cy)/fy, 1) is intersected with every (culled) plane at once; the ray
parameter of the nearest valid hit is the z-depth. Textures are sampled with trilinear mip-mapping.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.simulation.scene import Scene
from vslam.simulation.texture import sky_intensity


@dataclass
class RenderedView:
    """One rendered camera view: noise-free grey image (float32, 0..255), z-depth (metres, inf = sky), plane id."""

    image: np.ndarray
    depth: np.ndarray
    plane: np.ndarray


@lru_cache(maxsize=8)
def pixel_rays(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """Ray directions (H*W, 3) float32 in the camera frame with z = 1, row-major pixel order."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    d = d.astype(np.float32)
    d.flags.writeable = False
    return d


def visible_planes(scene: Scene, camera: StereoCamera, T_s_c: np.ndarray, near: float = 0.05) -> np.ndarray:
    """Indices of planes facing the camera with some part inside its view frustum (conservative)."""
    a = scene.arrays
    R, c = T_s_c[:3, :3], T_s_c[:3, 3]
    facing = np.einsum("pi,pi->p", a["normal"], c[None] - a["origin"]) > 1e-9
    corners = (a["origin"][:, None, :]
               + np.array([0, 1, 0, 1])[None, :, None] * (a["u"] * a["size"][:, :1])[:, None, :]
               + np.array([0, 0, 1, 1])[None, :, None] * (a["v"] * a["size"][:, 1:])[:, None, :])
    p = (corners - c) @ R  # camera-frame corners (P, 4, 3)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    w, h = camera.width, camera.height
    outside = (
        np.all(z < near, axis=1)
        | np.all(camera.fx * x + (camera.cx + 0.5) * z < 0, axis=1)
        | np.all(camera.fx * x - (w - 0.5 - camera.cx) * z > 0, axis=1)
        | np.all(camera.fy * y + (camera.cy + 0.5) * z < 0, axis=1)
        | np.all(camera.fy * y - (h - 0.5 - camera.cy) * z > 0, axis=1)
    )
    return np.flatnonzero(facing & ~outside)


def _screen_box(p_c: np.ndarray, camera: StereoCamera, near: float) -> tuple[int, int, int, int] | None:
    """Pixel bounding box (u0, v0, u1, v1), end exclusive, of a convex polygon (M, 3) in the camera frame.

    The polygon is first clipped to z >= near (Sutherland-Hodgman), so planes passing beside or under the
    camera (ground, near walls) get a correct, finite box.
    """
    pts = []
    m = len(p_c)
    for i in range(m):
        a, b = p_c[i], p_c[(i + 1) % m]
        if a[2] >= near:
            pts.append(a)
        if (a[2] >= near) != (b[2] >= near):
            pts.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
    if not pts:
        return None
    q = np.array(pts)
    u = camera.fx * q[:, 0] / q[:, 2] + camera.cx
    v = camera.fy * q[:, 1] / q[:, 2] + camera.cy
    u0 = max(int(np.floor(u.min())) - 1, 0)
    v0 = max(int(np.floor(v.min())) - 1, 0)
    u1 = min(int(np.ceil(u.max())) + 2, camera.width)
    v1 = min(int(np.ceil(v.max())) + 2, camera.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


def _cast(scene: Scene, camera: StereoCamera, T_s_c: np.ndarray, near: float) -> RenderedView:
    """Ray-cast one view at the camera's own resolution (z-buffer over each plane's screen bounding box)."""
    h, w = camera.height, camera.width
    rays = pixel_rays(camera.fx, camera.fy, camera.cx, camera.cy, w, h).reshape(h, w, 3)
    R, c = T_s_c[:3, :3], T_s_c[:3, 3]
    a = scene.arrays
    image = np.empty((h, w), dtype=np.float32)
    depth = np.full((h, w), np.inf, dtype=np.float32)
    plane = np.full((h, w), -1, dtype=np.int32)
    jobs = []
    for i in visible_planes(scene, camera, T_s_c, near):
        axes = np.stack([a["normal"][i], a["u"][i], a["v"][i]]) @ R  # rows n_c, u_c, v_c
        o_c = (a["origin"][i] - c) @ R
        lu, lv = a["size"][i]
        corners = o_c + np.array([[0, 0], [lu, 0], [lu, lv], [0, lv]]) @ axes[1:]
        box = _screen_box(corners, camera, near)
        if box is None:
            continue
        offs = (axes @ o_c).astype(np.float32)  # o.n, o.u, o.v
        jobs.append((i, box, axes.T.astype(np.float32), offs, np.float32(lu), np.float32(lv)))
    # Pass 1, visibility: per plane, intersect the rays of its box and keep hits nearer than the z-buffer.
    for i, (u0, v0, u1, v1), M, offs, lu, lv in jobs:
        D = rays[v0:v1, u0:u1] @ M
        with np.errstate(divide="ignore", invalid="ignore"):
            t = offs[0] / D[..., 0]
        s = t * D[..., 1] - offs[1]
        r = t * D[..., 2] - offs[2]
        zb = depth[v0:v1, u0:u1]
        ok = (t > near) & (t < zb) & (s >= 0) & (s <= lu) & (r >= 0) & (r <= lv)
        zb[ok] = t[ok]
        plane[v0:v1, u0:u1][ok] = i
    # Pass 2, shading: sample each plane's texture where it won, with a mip level from the pixel footprint.
    for i, (u0, v0, u1, v1), M, offs, lu, lv in jobs:
        mine = plane[v0:v1, u0:u1] == i
        if not mine.any():
            continue
        d = rays[v0:v1, u0:u1][mine]
        t = depth[v0:v1, u0:u1][mine]
        D = d @ M
        ray_len = np.sqrt(np.einsum("ni,ni->n", d, d))
        # Footprint of a pixel on the plane: distance / f, stretched by obliquity (geometric mean of both axes).
        cos = np.maximum(np.abs(D[:, 0]) / ray_len, np.float32(0.02))
        footprint = t * ray_len / np.float32(camera.fx) / np.sqrt(cos)
        pl = scene.planes[i]
        grey = pl.texture.sample(t * D[:, 1] - offs[1], t * D[:, 2] - offs[2], footprint)
        image[v0:v1, u0:u1][mine] = grey * pl.shade
    sky = plane < 0
    if sky.any():
        d_s = rays[sky] @ R.T.astype(np.float32)
        image[sky] = sky_intensity(np.arcsin(d_s[:, 2] / np.linalg.norm(d_s, axis=1)))
    return RenderedView(image, depth, plane)


def render_view(scene: Scene, camera: StereoCamera, T_s_c: np.ndarray, supersample: int = 1,
                near: float = 0.05) -> RenderedView:
    """Render the view of a camera at pose T_s_c (camera to scene); supersample s renders s x s rays per pixel."""
    if supersample <= 1:
        return _cast(scene, camera, np.asarray(T_s_c, float), near)
    s = int(supersample)
    # Sub-pixel centres at u + (k + 0.5)/s - 0.5: a camera with s-times the focal length and shifted principal point.
    hi = StereoCamera(camera.fx * s, camera.fy * s, camera.cx * s + (s - 1) / 2, camera.cy * s + (s - 1) / 2,
                      camera.baseline, camera.width * s, camera.height * s)
    v = _cast(scene, hi, np.asarray(T_s_c, float), near)
    h, w = camera.height, camera.width
    image = v.image.reshape(h, s, w, s).mean(axis=(1, 3))
    depth = v.depth.reshape(h, s, w, s).min(axis=(1, 3))  # the nearest surface inside the pixel
    plane = v.plane.reshape(h, s, w, s)[:, s // 2, :, s // 2]
    return RenderedView(image.astype(np.float32), depth, plane)


def right_camera_pose(T_s_c: np.ndarray, baseline: float) -> np.ndarray:
    """Pose of the right camera of a rectified rig: the left pose shifted by the baseline along its +x axis."""
    T = np.array(T_s_c, dtype=np.float64)
    T[:3, 3] = T[:3, 3] + T[:3, 0] * baseline
    return T


def apply_optics(image: np.ndarray, blur_sigma: float = 0.0, vignetting: float = 0.0) -> np.ndarray:
    """Grey image (float32) through a lens: Gaussian blur of blur_sigma px (optical point spread) and a radial
    brightness fall-off, 1 - vignetting * (r / r_corner)^2 with r the distance from the image centre (px)."""
    img = np.asarray(image, dtype=np.float32)
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma), borderType=cv2.BORDER_REFLECT)
    if vignetting > 0:
        h, w = img.shape
        y, x = np.ogrid[:h, :w]
        r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        img = img * (1.0 - float(vignetting) * r2).astype(np.float32)
    return img


def to_uint8(image: np.ndarray, noise_sigma: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """uint8 image from float grey levels, with additive Gaussian noise of noise_sigma grey levels (seeded rng)."""
    img = image
    if noise_sigma > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_stereo(scene: Scene, camera: StereoCamera, T_s_c: np.ndarray, noise_sigma: float = 0.0,
                  rng: np.random.Generator | None = None, supersample: int = 1, blur_sigma: float = 0.0,
                  vignetting: float = 0.0) -> tuple[np.ndarray, np.ndarray, RenderedView]:
    """Left and right uint8 images of the rig whose left camera is at T_s_c (optional lens blur in px, vignetting
    and sensor noise in grey levels, see apply_optics and to_uint8), and the noise-free left view (with depth)."""
    rng = rng if rng is not None else np.random.default_rng(0)
    left = render_view(scene, camera, T_s_c, supersample)
    right = render_view(scene, camera, right_camera_pose(T_s_c, camera.baseline), supersample)
    li = apply_optics(left.image, blur_sigma, vignetting)
    ri = apply_optics(right.image, blur_sigma, vignetting)
    return to_uint8(li, noise_sigma, rng), to_uint8(ri, noise_sigma, rng), left
