"""The synthetic world: textured planes (ground, building boxes, street objects) around a closed city-block loop.

Scene frame ("s"): x east, y north, z up, metres; the ground is z = 0. The road is a ring around a rectangular
inner block; the camera drives counter-clockwise in the right-hand lane (see `vslam.simulation.trajectory`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from vslam.simulation.texture import Texture, facade_texture, object_texture, scatter_shapes, add_grain

SUN_DIRECTION = np.array([0.45, -0.55, 0.70]) / np.linalg.norm([0.45, -0.55, 0.70])


@dataclass
class Plane:
    """A textured rectangle: origin + [0, size_u] * u_axis + [0, size_v] * v_axis; visible from the normal side."""

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    size: tuple[float, float]
    texture: Texture
    shade: float = 1.0

    @property
    def normal(self) -> np.ndarray:
        """Unit normal u x v (scene frame); the plane is seen only from this side."""
        n = np.cross(self.u_axis, self.v_axis)
        return n / np.linalg.norm(n)


def make_plane(origin, u_vec, v_vec, texture: Texture, shade: float | None = None) -> Plane:
    """Plane spanned by the edge vectors u_vec, v_vec (metres) from origin; shade from the sun if not given."""
    u_vec, v_vec = np.asarray(u_vec, float), np.asarray(v_vec, float)
    lu, lv = float(np.linalg.norm(u_vec)), float(np.linalg.norm(v_vec))
    p = Plane(np.asarray(origin, float), u_vec / lu, v_vec / lv, (lu, lv), texture, 1.0)
    p.shade = float(shade) if shade is not None else 0.6 + 0.4 * max(0.0, float(p.normal @ SUN_DIRECTION))
    return p


def wall(p0, p1, z0: float, z1: float, texture: Texture) -> Plane:
    """Vertical wall over the ground segment p0 -> p1 (x, y) from height z0 to z1, seen from the left of p0->p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return make_plane([p0[0], p0[1], z1], [p1[0] - p0[0], p1[1] - p0[1], 0.0], [0.0, 0.0, -(z1 - z0)], texture)


@dataclass
class Scene:
    """A list of textured planes, plus the ring-road layout they were built around (if any)."""

    planes: list[Plane]
    layout: "CityBlockLayout | None" = None
    objects: list[tuple[float, float, float, float]] = field(default_factory=list)  # x0, y0, x1, y1 footprints

    @cached_property
    def arrays(self) -> dict[str, np.ndarray]:
        """Stacked plane parameters for vectorised ray casting: origin, u, v, normal (P, 3), size (P, 2), shade (P,)."""
        return {
            "origin": np.array([p.origin for p in self.planes], dtype=np.float64),
            "u": np.array([p.u_axis for p in self.planes], dtype=np.float64),
            "v": np.array([p.v_axis for p in self.planes], dtype=np.float64),
            "normal": np.array([p.normal for p in self.planes], dtype=np.float64),
            "size": np.array([p.size for p in self.planes], dtype=np.float64),
            "shade": np.array([p.shade for p in self.planes], dtype=np.float32),
        }

    def texel_count(self) -> int:
        """Total level-0 texels of all textures (memory indicator)."""
        return int(sum({id(p.texture): p.texture.levels[0].size for p in self.planes}.values()))


@dataclass(frozen=True)
class CityBlockLayout:
    """Ring road around a rectangular block (metres, scene frame, centred on the origin)."""

    inner_half_x: float = 15.0  # inner block facades at x = +-inner_half_x
    inner_half_y: float = 9.0
    street_width: float = 10.0  # facade to facade
    sidewalk: float = 2.0
    lane_offset: float = 1.5  # camera path: right-hand lane, this far outward from the street centre line
    corner_radius: float = 8.0  # of the camera path at the block corners (before smoothing)

    @property
    def outer_half(self) -> tuple[float, float]:
        """Half sizes of the outer ring of facades."""
        return self.inner_half_x + self.street_width, self.inner_half_y + self.street_width

    @property
    def lane_half(self) -> tuple[float, float]:
        """Half sizes of the camera path's rounded rectangle."""
        d = self.street_width / 2 + self.lane_offset
        return self.inner_half_x + d, self.inner_half_y + d

    @property
    def centre_half(self) -> tuple[float, float]:
        """Half sizes of the street centre line."""
        d = self.street_width / 2
        return self.inner_half_x + d, self.inner_half_y + d


def rounded_rect_points(half_x: float, half_y: float, radius: float, step: float) -> np.ndarray:
    """Points (N, 2) every ~`step` metres along a closed rounded rectangle, counter-clockwise."""
    cx, cy = half_x - radius, half_y - radius
    n_arc = max(2, int(np.ceil(np.pi / 2 * radius / step)))
    pts = []
    for k, (sx, sy) in enumerate([(1, -1), (1, 1), (-1, 1), (-1, -1)]):
        a = np.linspace(-np.pi / 2 + k * np.pi / 2, k * np.pi / 2, n_arc)
        pts.append(np.column_stack([sx * cx + radius * np.cos(a), sy * cy + radius * np.sin(a)]))
    return np.concatenate(pts)


def resample_closed(points: np.ndarray, step: float) -> np.ndarray:
    """Points (M, 2) evenly spaced by ~step metres along the closed polyline `points` (N, 2)."""
    closed = np.vstack([points, points[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = int(np.round(s[-1] / step))
    q = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(q, s, closed[:, 0]), np.interp(q, s, closed[:, 1])])


def ground_texture(rng: np.random.Generator, layout: CityBlockLayout, half: tuple[float, float],
                   texel: float) -> np.ndarray:
    """Ground seen from above (rows along +y from y=-half_y): asphalt ring, lane markings, paved sidewalks."""
    hx, hy = half
    w, h = int(np.ceil(2 * hx / texel / 64)) * 64, int(np.ceil(2 * hy / texel / 64)) * 64
    px = 1.0 / texel
    # Texel centres in scene coordinates.
    xs = (np.arange(w, dtype=np.float32) + 0.5) * texel - hx
    ys = (np.arange(h, dtype=np.float32) + 0.5) * texel - hy
    X, Y = np.meshgrid(xs, ys)
    ix, iy = layout.inner_half_x, layout.inner_half_y
    ox, oy = layout.outer_half
    sw = layout.sidewalk
    dist_in = np.maximum(np.abs(X) - ix, np.abs(Y) - iy)  # > 0 outside the inner block (Chebyshev-like offset)
    dist_out = np.maximum(np.abs(X) - ox, np.abs(Y) - oy)  # < 0 inside the outer facades
    road = (dist_in > sw) & (dist_out < -sw)
    # Paving slabs of 0.6 m with a random tone each, dark joints.
    slab = 0.6
    si = np.floor((X + hx) / slab).astype(np.int64)
    sj = np.floor((Y + hy) / slab).astype(np.int64)
    tones = rng.uniform(120, 200, size=(int(si.max()) + 1, int(sj.max()) + 1)).astype(np.float32)
    img = tones[si, sj]
    joint = (np.mod(X + hx, slab) < 0.03) | (np.mod(Y + hy, slab) < 0.03)
    img[joint] = 80
    # Asphalt: dark base with blobs, patches and manholes at several scales.
    asphalt = np.full((h, w), 85, dtype=np.float32)
    scatter_shapes(rng, asphalt, int(4 * hx * hy * 1.2), (0.08 * px, 0.5 * px), (55, 125))
    scatter_shapes(rng, asphalt, int(4 * hx * hy * 0.02), (0.8 * px, 3.0 * px), (60, 110), ellipse_share=0.2)
    add_grain(rng, asphalt, 6.0, blur_texels=1.0)
    img = np.where(road, asphalt, img)
    # Kerbs: a bright line along both road edges.
    kerb = ~road & (((dist_in > sw - 0.15) & (dist_in <= sw)) | ((dist_out < -sw + 0.15) & (dist_out >= -sw)))
    img[kerb] = 215
    # Lane markings: dashed centre line (3 m dash, 3 m gap) and a solid edge line on both sides.
    chx, chy = layout.centre_half
    centre = resample_closed(rounded_rect_points(chx, chy, layout.corner_radius - layout.lane_offset, 0.05), 0.05)
    seg = np.linalg.norm(np.diff(centre, axis=0, append=centre[:1]), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    on = np.mod(arc, 6.0) < 3.0

    def to_px(p: np.ndarray) -> np.ndarray:
        return np.round((p + [hx, hy]) * px * 8).astype(np.int32)  # 3 fractional bits for cv2's shift=3

    for run in np.split(np.arange(len(on)), np.flatnonzero(np.diff(on.astype(np.int8))) + 1):
        if on[run[0]] and len(run) > 1:
            cv2.polylines(img, [to_px(centre[run])], False, 235.0, max(1, int(0.12 * px)), cv2.LINE_AA, 3)
    for bx, by in ((ix + sw + 0.35, iy + sw + 0.35), (ox - sw - 0.35, oy - sw - 0.35)):
        rect = np.array([[-bx, -by], [bx, -by], [bx, by], [-bx, by]])
        cv2.polylines(img, [to_px(rect)], True, 225.0, max(1, int(0.1 * px)), cv2.LINE_AA, 3)
    return np.clip(img, 0, 255)


def _box(rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float, z1: float, texel: float,
         skip_normal: np.ndarray | None = None, facade_normal: np.ndarray | None = None, top: bool = False
         ) -> list[Plane]:
    """Planes of an axis-aligned box on the ground with outward normals (optionally without one hidden wall)."""
    corners = [(x0, y0), (x0, y1), (x1, y1), (x1, y0)]  # clockwise seen from above: left side is outside
    planes = []
    for a, b in zip(corners, corners[1:] + corners[:1]):
        length = float(np.hypot(b[0] - a[0], b[1] - a[1]))
        outward = np.array([-(b[1] - a[1]), b[0] - a[0], 0.0]) / length  # left of a->b
        if skip_normal is not None and np.allclose(outward, skip_normal):
            continue
        if facade_normal is not None and np.allclose(outward, facade_normal):
            wall_texel = texel
            tex = facade_texture(rng, length, z1, wall_texel)
        else:
            # Side walls of buildings show only in slivers: a coarser texture keeps memory down.
            wall_texel = texel if facade_normal is None else 2 * texel
            tex = object_texture(rng, length, z1, wall_texel)
        planes.append(wall(a, b, 0.0, z1, Texture.from_image(tex, wall_texel)))
    if top:
        tex = object_texture(rng, x1 - x0, y1 - y0, texel)
        planes.append(make_plane([x0, y0, z1], [x1 - x0, 0, 0], [0, y1 - y0, 0], Texture.from_image(tex, texel)))
    return planes


def _building_row(rng: np.random.Generator, start: np.ndarray, along: np.ndarray, into: np.ndarray, length: float,
                  depth: float, texel: float) -> list[Plane]:
    """Boxes side by side along a street edge: random widths, heights and set-backs (ends flush, no gaps)."""
    planes = []
    x = 0.0
    while x < length - 1e-6:
        width = min(rng.uniform(6.0, 14.0), length - x)
        if length - x - width < 4.0:  # avoid a sliver at the end
            width = length - x
        first, last = x == 0.0, x + width >= length - 1e-6
        setback = 0.0 if (first or last) else float(rng.choice([0.0, 0.0, rng.uniform(0.4, 1.5)]))
        height = rng.uniform(6.0, 18.0)
        p0 = start + along * x + into * setback
        p1 = start + along * (x + width) + into * (setback + depth)
        lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
        into3 = np.array([into[0], into[1], 0.0])
        planes += _box(rng, lo[0], lo[1], hi[0], hi[1], height, texel, skip_normal=into3, facade_normal=-into3)
        x += width
    return planes


def _street_objects(rng: np.random.Generator, layout: CityBlockLayout, texel: float
                    ) -> tuple[list[Plane], list[tuple[float, float, float, float]]]:
    """Poles, bins, kiosks on both sidewalks and a few stopped cars in the opposite lane, on the straights only."""
    planes, footprints = [], []
    lx, ly = layout.lane_half
    straight = {0: lx - layout.corner_radius, 1: ly - layout.corner_radius}
    ix, iy = layout.inner_half_x, layout.inner_half_y
    # Each side of the block: (axis the side runs along, -1 for the south/west side or +1 for north/east).
    for along_axis, side in [(0, -1), (1, 1), (0, 1), (1, -1)]:
        across_axis = 1 - along_axis
        inner = (iy if along_axis == 0 else ix)
        half_len = straight[along_axis] - 2.0
        items = []
        t = -half_len + rng.uniform(0, 3)
        while t < half_len:
            lateral = rng.choice([0.6, layout.street_width - 0.6, layout.street_width - 1.2, 1.2])
            kind = rng.choice(["pole", "pole", "bin", "kiosk"])
            size = {"pole": (0.18, 0.18, rng.uniform(3.0, 5.0)), "bin": (rng.uniform(0.5, 0.9), 0.6, 1.0),
                    "kiosk": (rng.uniform(1.5, 2.5), rng.uniform(1.0, 1.4), rng.uniform(2.2, 2.8))}[kind]
            items.append((t, lateral, size))
            t += rng.uniform(4.0, 9.0)
        # Stopped cars in the opposite (inner) lane.
        for t in rng.uniform(-half_len + 3, half_len - 3, size=rng.integers(1, 3)):
            items.append((float(t), layout.sidewalk + 0.3 + 0.9, (4.2, 1.8, 1.45)))
        for t, lateral, (sa, sc, sz) in items:
            c_across = side * (inner + lateral)
            c = np.zeros(2)
            c[along_axis], c[across_axis] = t, c_across
            half = np.zeros(2)
            half[along_axis], half[across_axis] = sa / 2, sc / 2
            lo, hi = c - half, c + half
            if any(lo[0] < f[2] + 0.5 and f[0] < hi[0] + 0.5 and lo[1] < f[3] + 0.5 and f[1] < hi[1] + 0.5
                   for f in footprints):
                continue  # keep objects apart (0.5 m), so each is a separate, fully visible box
            planes += _box(rng, lo[0], lo[1], hi[0], hi[1], float(sz), texel, top=sz < 3.0)
            footprints.append((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))
    return planes, footprints


def build_city_block(seed: int = 0, layout: CityBlockLayout | None = None, texel: float = 0.025) -> Scene:
    """The sample world: ground, a block of buildings inside the ring road, a ring of buildings outside, objects."""
    layout = layout or CityBlockLayout()
    rng = np.random.default_rng(seed)
    ix, iy = layout.inner_half_x, layout.inner_half_y
    ox, oy = layout.outer_half
    depth = 8.0
    planes: list[Plane] = []
    # Inner block, facades facing outward (into the street): one row per side, rows overlap at the corners.
    e = np.eye(2)
    planes += _building_row(rng, np.array([-ix, -iy]), e[0], e[1], 2 * ix, min(depth, iy), texel)  # south
    planes += _building_row(rng, np.array([ix, -iy]), e[1], -e[0], 2 * iy, min(depth, ix), texel)  # east
    planes += _building_row(rng, np.array([ix, iy]), -e[0], -e[1], 2 * ix, min(depth, iy), texel)  # north
    planes += _building_row(rng, np.array([-ix, iy]), -e[1], e[0], 2 * iy, min(depth, ix), texel)  # west
    # Outer ring, facades facing inward; the south/north rows run on past the corners to close them.
    planes += _building_row(rng, np.array([-ox - depth, -oy]), e[0], -e[1], 2 * (ox + depth), depth, texel)
    planes += _building_row(rng, np.array([ox, -oy]), e[1], e[0], 2 * oy, depth, texel)
    planes += _building_row(rng, np.array([ox + depth, oy]), -e[0], e[1], 2 * (ox + depth), depth, texel)
    planes += _building_row(rng, np.array([-ox, oy]), -e[1], -e[0], 2 * oy, depth, texel)
    objs, footprints = _street_objects(rng, layout, texel)
    planes += objs
    gh = (ox + 1.0, oy + 1.0)
    gtex = Texture.from_image(ground_texture(rng, layout, gh, 0.04), 0.04)
    planes.append(make_plane([-gh[0], -gh[1], 0.0], [2 * gh[0], 0, 0], [0, 2 * gh[1], 0], gtex))
    return Scene(planes=planes, layout=layout, objects=footprints)
