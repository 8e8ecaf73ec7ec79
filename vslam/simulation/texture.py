"""Procedural grey textures (seeded) and their mip-mapped, bilinear sampling at plane coordinates in metres.

Texture convention: texel (row i, column j) of level 0 covers plane coordinates
s in [j*T, (j+1)*T), r in [i*T, (i+1)*T) metres (T = texel size), i.e. its centre is at ((j+0.5)T, (i+0.5)T).
Level l halves the resolution l times with 2x2 box averaging, which keeps that centre convention exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

N_LEVELS = 7


def _box_downsample(img: np.ndarray) -> np.ndarray:
    """Half-resolution image by 2x2 averaging (odd trailing row/column dropped)."""
    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    a = img[:h, :w]
    return 0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2])


@dataclass
class Texture:
    """Mip pyramid of a grey texture (float32, 0..255); level 0 has `texel` metres per texel."""

    levels: list[np.ndarray]
    texel: float
    wrap: bool = False

    @classmethod
    def from_image(cls, image: np.ndarray, texel: float, wrap: bool = False, n_levels: int = N_LEVELS) -> "Texture":
        """Texture with a mip pyramid built from a float image (rows along the plane's v axis), texel in metres."""
        levels = [np.ascontiguousarray(image, dtype=np.float32)]
        while len(levels) < n_levels and min(levels[-1].shape) >= 4:
            levels.append(_box_downsample(levels[-1]).astype(np.float32))
        return cls(levels=levels, texel=float(texel), wrap=wrap)

    def _bilinear(self, level: int, s: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Bilinear sample of one pyramid level at plane coordinates s, r (metres); cv2.remap does the gather."""
        scale = np.float32(1.0 / (self.texel * (1 << level)))
        # remap puts texel centres at integer map coordinates, hence the -0.5 (texel j is centred at (j+0.5)T).
        x = (s * scale - np.float32(0.5)).reshape(1, -1)
        y = (r * scale - np.float32(0.5)).reshape(1, -1)
        border = cv2.BORDER_WRAP if self.wrap else cv2.BORDER_REPLICATE
        out = np.empty(x.size, dtype=np.float32)
        # remap maps are limited to 32767 columns: sample in chunks.
        for k in range(0, x.size, 32000):
            out[k:k + 32000] = cv2.remap(self.levels[level], x[:, k:k + 32000], y[:, k:k + 32000],
                                         cv2.INTER_LINEAR, borderMode=border).reshape(-1)
        return out

    def sample(self, s: np.ndarray, r: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear (mip-mapped) sample at plane coordinates s, r (metres) for pixel footprints in metres."""
        n_lv = len(self.levels)
        lod = np.log2(np.maximum(footprint / np.float32(self.texel), np.float32(1.0)))
        lod = np.minimum(lod, np.float32(n_lv - 1))
        l0 = np.floor(lod).astype(np.int8)
        frac = lod - l0
        out = np.empty(s.shape, dtype=np.float32)
        for lv in np.unique(l0):
            m = l0 == lv
            lv = int(lv)
            a = self._bilinear(lv, s[m], r[m])
            if lv + 1 < n_lv:
                b = self._bilinear(lv + 1, s[m], r[m])
                f = frac[m]
                a = a * (1 - f) + b * f
            out[m] = a
        return out


# ---------------------------------------------------------------------------------------------------------
# Procedural content. All drawing is piecewise constant with sharp edges (many distinctive FAST corners, and
# PNG-friendly) plus optional low-amplitude grain.


def _canvas(width_m: float, height_m: float, texel: float, base: float) -> np.ndarray:
    """Float32 canvas covering width_m x height_m at `texel` metres, sized to a multiple of 2**(N_LEVELS-1)."""
    m = 1 << (N_LEVELS - 1)
    w = int(np.ceil(width_m / texel / m)) * m
    h = int(np.ceil(height_m / texel / m)) * m
    return np.full((h, w), base, dtype=np.float32)


def _rect(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, value: float) -> None:
    """Fill an axis-aligned rectangle given in texel coordinates."""
    cv2.rectangle(img, (int(round(x0)), int(round(y0))), (int(round(x1)) - 1, int(round(y1)) - 1), float(value), -1)


def scatter_shapes(
    rng: np.random.Generator,
    img: np.ndarray,
    count: int,
    size_range: tuple[float, float],
    value_range: tuple[float, float],
    region: tuple[int, int, int, int] | None = None,
    ellipse_share: float = 0.35,
) -> None:
    """Draw `count` random rectangles/ellipses/triangles (sizes in texels, log-uniform) in place ("dead leaves")."""
    h, w = img.shape
    x_lo, y_lo, x_hi, y_hi = region if region is not None else (0, 0, w, h)
    lo, hi = np.log(size_range[0]), np.log(size_range[1])
    sizes = np.exp(rng.uniform(lo, hi, size=(count, 2)))
    cx = rng.uniform(x_lo, x_hi, count)
    cy = rng.uniform(y_lo, y_hi, count)
    vals = rng.uniform(value_range[0], value_range[1], count)
    kinds = rng.uniform(0, 1, count)
    angles = rng.uniform(0, 180, count)
    for i in range(count):
        sx, sy = sizes[i]
        if kinds[i] < ellipse_share:
            cv2.ellipse(img, (int(cx[i]), int(cy[i])), (max(1, int(sx / 2)), max(1, int(sy / 2))),
                        float(angles[i]), 0, 360, float(vals[i]), -1, cv2.LINE_AA)
        elif kinds[i] < ellipse_share + 0.1:
            pts = np.array([[cx[i], cy[i] - sy / 2], [cx[i] - sx / 2, cy[i] + sy / 2],
                            [cx[i] + sx / 2, cy[i] + sy / 2]])
            cv2.fillConvexPoly(img, pts.astype(np.int32), float(vals[i]), cv2.LINE_AA)
        else:
            _rect(img, cx[i] - sx / 2, cy[i] - sy / 2, cx[i] + sx / 2, cy[i] + sy / 2, vals[i])


def add_grain(rng: np.random.Generator, img: np.ndarray, amplitude: float, blur_texels: float = 0.0) -> None:
    """Add zero-mean uniform grain of +-amplitude grey levels in place (optionally blurred, for smooth mottling)."""
    if amplitude <= 0:
        return
    g = rng.uniform(-1.0, 1.0, img.shape).astype(np.float32)
    if blur_texels > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_texels)
        g /= max(float(np.abs(g).max()), 1e-6)
    img += amplitude * g


def facade_texture(rng: np.random.Generator, width_m: float, height_m: float, texel: float) -> np.ndarray:
    """Building front: floors of distinct windows, a shop-front ground floor with signs, posters and blobs."""
    base = rng.uniform(70, 190)
    img = _canvas(width_m, height_m, texel, base)
    h, w = img.shape
    px = 1.0 / texel  # texels per metre
    # Large-scale facade panels (cladding, paint patches) so that even distant frames have structure.
    scatter_shapes(rng, img, int(width_m * height_m / 12) + 2, (1.5 * px, 6 * px), (base - 45, base + 45),
                   ellipse_share=0.1)
    floor_h = rng.uniform(2.8, 3.4)
    ground_floor = 4.0
    # Ground floor: shop fronts and signs of varied size and intensity.
    x = rng.uniform(0, 1.0)
    while x < width_m:
        shop_w = rng.uniform(2.0, 6.0)
        glass = rng.uniform(15, 90)
        _rect(img, x * px, (height_m - 3.2) * px, min(x + shop_w - 0.4, width_m) * px, (height_m - 0.1) * px, glass)
        scatter_shapes(rng, img, int(shop_w * 6), (0.1 * px, 0.8 * px), (0, 255),
                       region=(int(x * px), int((height_m - 3.1) * px), int(min(x + shop_w - 0.4, width_m) * px),
                               int((height_m - 0.3) * px)))
        sign_v = rng.uniform(0, 255)
        _rect(img, (x + 0.2) * px, (height_m - 3.9) * px, (x + shop_w - 0.6) * px, (height_m - 3.35) * px, sign_v)
        # "Lettering": small rectangles in high contrast to the sign.
        n_chars = int(shop_w * 3)
        cx = x + 0.35 + np.cumsum(rng.uniform(0.1, 0.35, n_chars))
        for c in cx[cx < x + shop_w - 0.8]:
            _rect(img, c * px, (height_m - 3.8) * px, (c + rng.uniform(0.06, 0.2)) * px,
                  (height_m - 3.45) * px, 255 - sign_v)
        x += shop_w
    # Upper floors: a grid of windows, every one different (frames, curtains, lit or dark, mullions).
    top = height_m - ground_floor
    win_w, win_h = rng.uniform(0.9, 1.6), rng.uniform(1.2, 1.8)
    pitch = rng.uniform(win_w + 0.8, win_w + 2.2)
    y_floor = top
    while y_floor - floor_h > 0.3:
        y1 = y_floor - 0.7
        y0 = y1 - win_h
        xw = rng.uniform(0.4, pitch)
        while xw + win_w < width_m - 0.2:
            if rng.uniform() < 0.9:
                frame = rng.uniform(0, 255)
                glass = rng.uniform(10, 240)
                _rect(img, (xw - 0.1) * px, (y0 - 0.1) * px, (xw + win_w + 0.1) * px, (y1 + 0.15) * px, frame)
                _rect(img, xw * px, y0 * px, (xw + win_w) * px, y1 * px, glass)
                if rng.uniform() < 0.5:  # curtain covering part of the window
                    cw = rng.uniform(0.2, 0.7) * win_w
                    side = xw if rng.uniform() < 0.5 else xw + win_w - cw
                    _rect(img, side * px, y0 * px, (side + cw) * px, (y0 + rng.uniform(0.4, 1.0) * win_h) * px,
                          rng.uniform(40, 230))
                if rng.uniform() < 0.6:  # mullions
                    _rect(img, (xw + win_w / 2 - 0.04) * px, y0 * px, (xw + win_w / 2 + 0.04) * px, y1 * px, frame)
                    yt = y0 + rng.uniform(0.25, 0.45) * win_h
                    _rect(img, xw * px, (yt - 0.03) * px, (xw + win_w) * px, (yt + 0.03) * px, frame)
            xw += pitch
        y_floor -= floor_h
    # Posters, graffiti blobs, small details at several scales.
    scatter_shapes(rng, img, int(width_m * 1.5), (0.3 * px, 1.2 * px), (0, 255),
                   region=(0, int((height_m - 3.0) * px), w, int(height_m * px)))
    scatter_shapes(rng, img, int(width_m * height_m * 0.6), (0.05 * px, 0.3 * px), (0, 255))
    return np.clip(img, 0, 255)


def object_texture(rng: np.random.Generator, width_m: float, height_m: float, texel: float) -> np.ndarray:
    """Surface of a street object (kiosk, parked car, pole): dead leaves of mid-scale shapes."""
    base = rng.uniform(30, 220)
    img = _canvas(width_m, height_m, texel, base)
    px = 1.0 / texel
    scatter_shapes(rng, img, int(width_m * height_m * 3) + 4, (0.1 * px, 0.9 * px), (0, 255))
    return np.clip(img, 0, 255)


def sky_intensity(elevation: np.ndarray) -> np.ndarray:
    """Featureless sky brightness (grey levels) for ray elevations in radians: brighter near the horizon."""
    return (225.0 - 60.0 * np.clip(elevation, 0.0, 1.2)).astype(np.float32)
