"""Stereo rectification at load time: maps computed once per sequence, one cv2.remap per image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.errors import VslamError


@dataclass(frozen=True)
class StereoRectification:
    """Rectifying rotations R1, R2 (raw camera -> rectified camera), rectified projections P1, P2 (3x4, px) and,
    when known, the 4x4 disparity-to-depth matrix Q of cv2.stereoRectify."""

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray | None = None


def stereo_rectify(
    K1: np.ndarray, D1: np.ndarray, K2: np.ndarray, D2: np.ndarray, R: np.ndarray, T: np.ndarray,
    size: tuple[int, int],
) -> StereoRectification:
    """cv2.stereoRectify (alpha=0, zero disparity) for x_right = R x_left + T (metres); size (width, height) px.

    The project's one call of cv2.stereoRectify: alpha=0 keeps only valid pixels, CALIB_ZERO_DISPARITY gives both
    rectified cameras the same principal point, so disparity = fx * baseline / depth.
    """
    import cv2

    R1, R2, P1, P2, Q, _roi1, _roi2 = cv2.stereoRectify(
        np.asarray(K1, np.float64), np.asarray(D1, np.float64), np.asarray(K2, np.float64),
        np.asarray(D2, np.float64), (int(size[0]), int(size[1])), np.asarray(R, np.float64),
        np.asarray(T, np.float64).reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )
    return StereoRectification(R1, R2, P1, P2, Q)


class StereoRectifier:
    """Undistort-and-rectify maps for a stereo pair, built once; `__call__` remaps one left/right pair."""

    def __init__(
        self,
        K1: np.ndarray, D1: np.ndarray, K2: np.ndarray, D2: np.ndarray, rect: StereoRectification,
        size_in: tuple[int, int], size_out: tuple[int, int], source: str,
    ) -> None:
        import cv2

        self.size_in = (int(size_in[0]), int(size_in[1]))
        self.size_out = (int(size_out[0]), int(size_out[1]))
        self.source = source
        # Fixed-point maps (CV_16SC2) make each remap about twice as fast as float maps, same bilinear result.
        self._maps = [
            cv2.initUndistortRectifyMap(
                np.asarray(K, np.float64), np.asarray(D, np.float64), np.asarray(Rr, np.float64),
                np.asarray(P, np.float64)[:3, :3], self.size_out, cv2.CV_16SC2,
            )
            for K, D, Rr, P in ((K1, D1, rect.R1, rect.P1), (K2, D2, rect.R2, rect.P2))
        ]

    def remap(self, image: np.ndarray, side: int, path: str) -> np.ndarray:
        """Rectified copy of a raw image (side 0 left, 1 right); VslamError if its size differs from the calibration."""
        import cv2

        h, w = image.shape[:2]
        if (w, h) != self.size_in:
            raise VslamError(
                f"{path}: image is {w}x{h} but the calibration in {self.source} is for "
                f"{self.size_in[0]}x{self.size_in[1]}; use the calibration of this camera"
            )
        m1, m2 = self._maps[side]
        return cv2.remap(image, m1, m2, cv2.INTER_LINEAR)
