"""A picture of the dense mesh without a display: its vertices splatted through a z-buffer into virtual pinhole
cameras (numpy), shaded by their normals, two views side by side (overview from above, street view behind the
first keyframe)."""

from __future__ import annotations

import numpy as np

SKY = np.array([236, 240, 246], np.uint8)


def look_at(eye: np.ndarray, target: np.ndarray, down: np.ndarray) -> np.ndarray:
    """T_w_v (4x4) of a virtual camera at `eye` looking at `target` (world, metres), image rows along `down`."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(down, z)
    if np.linalg.norm(x) < 1e-9:  # looking along `down`: any horizontal x
        x = np.cross(np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0]), z)
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def splat(points: np.ndarray, colours: np.ndarray, T_w_v: np.ndarray, f: float, width: int, height: int,
          point_size_m: float) -> np.ndarray:
    """uint8 RGB image (height, width, 3): points (N, 3) world with colours (N, 3) in [0, 1] seen from T_w_v
    (focal f px, centred principal point), each drawn as a square of its projected size (1..7 px), nearest wins."""
    R, t = T_w_v[:3, :3], T_w_v[:3, 3]
    p = (points - t) @ R
    z = p[:, 2]
    keep = z > 0.2
    p, z, c = p[keep], z[keep], colours[keep]
    u = f * p[:, 0] / z + (width - 1) / 2
    v = f * p[:, 1] / z + (height - 1) / 2
    size = np.clip(np.ceil(f * point_size_m / z), 1, 7).astype(np.int64)
    us, vs, zs, cs = [], [], [], []
    for s in np.unique(size):
        m = size == s
        offs = np.arange(s) - (s - 1) // 2
        du, dv = np.meshgrid(offs, offs)
        us.append((np.rint(u[m])[:, None] + du.ravel()[None]).ravel())
        vs.append((np.rint(v[m])[:, None] + dv.ravel()[None]).ravel())
        zs.append(np.repeat(z[m], s * s))
        cs.append(np.repeat(c[m], s * s, axis=0))
    image = np.tile(SKY, (height, width, 1))
    if not us:
        return image
    uu, vv, zz, cc = (np.concatenate(a) for a in (us, vs, zs, cs))
    ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
    pix = (vv[ok] * width + uu[ok]).astype(np.int64)
    order = np.lexsort((zz[ok], pix))  # by pixel, nearest first
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
    flat = image.reshape(-1, 3)
    flat[pix[first]] = np.clip(cc[ok][first] * 255.0, 0, 255).astype(np.uint8)
    return image


def shaded_colours(colours: np.ndarray, normals: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Vertex colours (N, 3) in [0, 1] times a Lambert factor 0.45 + 0.55 |n . light| (light: unit, world)."""
    lam = 0.45 + 0.55 * np.abs(normals @ light)
    return colours * lam[:, None]


def mesh_views(vertices: np.ndarray, colours: np.ndarray, normals: np.ndarray, poses: np.ndarray,
               voxel_m: float, width: int = 900, height: int = 520) -> tuple[np.ndarray, np.ndarray]:
    """(overview, street view) RGB images of a mesh's vertices; poses (K, 4, 4) T_w_c of the keyframes place the
    virtual cameras: the overview looks down at the trajectory's middle from behind and above, the street view
    from 6 m behind and 3 m above the first keyframe along its view."""
    down = poses[:, :3, 1].mean(axis=0)
    down /= np.linalg.norm(down)
    pos = poses[:, :3, 3]
    fwd = poses[0, :3, 2] - (poses[0, :3, 2] @ down) * down
    fwd /= np.linalg.norm(fwd)
    light = -down * 0.8 + fwd * 0.3 + np.cross(down, fwd) * 0.5
    light /= np.linalg.norm(light)
    col = shaded_colours(colours, normals, light)
    f = 0.75 * width
    centre = 0.5 * (pos.min(axis=0) + pos.max(axis=0))
    # The overview looks across the trajectory's longest horizontal extent, from the side and above, so a straight
    # drive fills the picture as well as a loop does.
    flat = pos - centre
    flat = flat - np.outer(flat @ down, down)
    main = np.linalg.svd(flat, full_matrices=False)[2][0] if len(pos) > 1 and np.ptp(flat) > 1e-6 else fwd
    main = main - (main @ down) * down
    main /= max(np.linalg.norm(main), 1e-12)
    side = np.cross(down, main)
    half = 0.5 * float(np.ptp(flat @ main)) + 8.0
    depth = 0.5 * float(np.ptp(flat @ side)) + 8.0
    eye = centre - side * (depth + half * 0.6) - down * half * 0.9
    dist = float(np.linalg.norm(eye - centre))
    f_over = 0.45 * width * dist / half
    over = splat(vertices, col, look_at(eye, centre, down), f_over, width, height, voxel_m * 1.2)
    p0 = pos[0]
    street = look_at(p0 - fwd * 6.0 - down * 3.0, p0 + fwd * 20.0 + down * 1.0, down)
    near = splat(vertices, col, street, f, width, height, voxel_m * 1.2)
    return over, near


def write_mesh_picture(path, vertices: np.ndarray, colours: np.ndarray, normals: np.ndarray, poses: np.ndarray,
                       voxel_m: float, title: str) -> None:
    """mesh_view.png: the two views side by side with titles (matplotlib, Agg)."""
    from vslam.viz.run_plots import pyplot

    over, near = mesh_views(vertices, colours, normals, poses, voxel_m)
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.9))
    for ax, img, name in ((axes[0], over, "overview from the side, above"), (axes[1], near, "behind the first keyframe")):
        ax.imshow(img)
        ax.set_title(name, fontsize=10)
        ax.axis("off")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=100)
    plt.close(fig)
