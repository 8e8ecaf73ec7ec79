"""Whitened stereo reprojection residuals (u_left, v, u_right) and their Jacobians, stored one contiguous row per
component ((3, O), (3, 10, O)) so that the element-wise passes over thousands of observations run on long
unit-stride rows. Shared by the motion-only refinement and the windowed bundle adjustment.

Poses T_w_c are perturbed on the right, T Exp(delta), tangent order [rotation, translation]; points in metres.
"""

from __future__ import annotations

import numpy as np

from vslam.geometry.camera import StereoCamera

# Rows of the Jacobian stack returned by residual_jacobians.
POSE = slice(0, 6)
RESIDUAL = 6
OFFSET = 7
POINT = slice(8, 11)


def upper_entries(W: np.ndarray) -> np.ndarray:
    """The six upper-triangle entries (6, O) of upper-triangular 3x3 whitening matrices W (O, 3, 3), in the order
    w00, w01, w02, w11, w12, w22, each a contiguous row."""
    return np.ascontiguousarray(W[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]].T)


def camera_points(blocks: list[slice], T_c_w: np.ndarray, points_obs: np.ndarray) -> np.ndarray:
    """Camera-frame points (3, O) in metres of observations sorted by keyframe (`blocks[k]` is keyframe k's run),
    from the observed world points (3, O) and the inverse poses T_c_w (K, 4, 4)."""
    X = np.empty_like(points_obs)
    for k, sl in enumerate(blocks):  # K keyframes: one small matrix product each
        X[:, sl] = T_c_w[k, :3, :3] @ points_obs[:, sl] + T_c_w[k, :3, 3:]
    return X


def whitened_residuals(
    meas: np.ndarray, X: np.ndarray, camera: StereoCamera, W: np.ndarray, offset: float = 0.0
) -> np.ndarray:
    """Whitened residuals (3, O) of camera-frame points X (3, O): W (meas - predicted (u_l, v, u_r)), with meas
    (3, O) px (u_r = 0 where it is not used: W has no weight there) and W's upper entries (6, O). A disparity
    offset (px) is one the measured disparities lack: measured d = fx b / z - offset, so u_r = u_l - d."""
    iz = 1.0 / np.maximum(X[2], 1e-6)
    u = camera.fx * X[0] * iz + camera.cx
    r0 = meas[0] - u
    r1 = meas[1] - (camera.fy * X[1] * iz + camera.cy)
    r2 = meas[2] - (u - camera.bf * iz + offset)
    out = np.empty_like(X)
    out[0] = W[0] * r0 + W[1] * r1 + W[2] * r2
    out[1] = W[3] * r1 + W[4] * r2
    out[2] = W[5] * r2
    return out


def residual_jacobians(
    X: np.ndarray, R: np.ndarray, blocks: list[slice], camera: StereoCamera, W: np.ndarray, rw: np.ndarray,
    points: bool = True,
) -> np.ndarray:
    """Whitened Jacobians of the predictions beside the residuals, observations sorted by keyframe: J (3, 11, O) =
    [pose (rot, trans) | whitened residual | disparity offset | world point] (rows POSE, RESIDUAL, OFFSET, POINT;
    (3, 8, O) without the point rows when `points` is False), from camera-frame points X (3, O), rotations R_c_w
    (K, 3, 3), W's upper entries (6, O) and whitened residuals rw (3, O). The residual row makes each
    normal-equation block and its gradient one product."""
    # W @ Jproj, with Jproj = d(u_l, v, u_r)/dX_c = [[a, 0, c0], [0, b, c1], [a, 0, c2]],
    # a = fx/z, b = fy/z, c0 = -fx x/z^2, c1 = -fy y/z^2, c2 = c0 + bf/z^2.
    x, y, z = X
    iz = 1.0 / np.maximum(z, 1e-6)
    a, b = camera.fx * iz, camera.fy * iz
    c0 = -a * x * iz
    c1 = -b * y * iz
    c2 = c0 + camera.bf * iz * iz
    w00, w01, w02, w11, w12, w22 = W
    J = np.empty((3, 11 if points else 8, len(x)))
    WJ = J[:, 3:6]  # -(W Jproj): the translation rows, dX_c/dv = -I
    WJ[0, 0] = -(w00 + w02) * a
    WJ[0, 1] = -w01 * b
    WJ[0, 2] = -(w00 * c0 + w01 * c1 + w02 * c2)
    WJ[1, 0] = -w12 * a
    WJ[1, 1] = -w11 * b
    WJ[1, 2] = -(w11 * c1 + w12 * c2)
    WJ[2, 0] = -w22 * a
    WJ[2, 1] = 0.0
    WJ[2, 2] = -w22 * c2
    # X_c(T Exp(d)) = Exp(-d) X_c  ->  dX_c/d[w, v] = [ [X_c]x , -I ];  dX_c/dX_w = R_c_w.
    # Row q of W Jproj times [X]x is the cross product q x X (here written with -WJ).
    J[:, 0] = WJ[:, 2] * y - WJ[:, 1] * z
    J[:, 1] = WJ[:, 0] * z - WJ[:, 2] * x
    J[:, 2] = WJ[:, 1] * x - WJ[:, 0] * y
    J[:, RESIDUAL] = rw
    # The offset moves the predicted u_r by +1 px: column 2 of W.
    J[0, OFFSET], J[1, OFFSET], J[2, OFFSET] = w02, w12, w22
    if points:
        for k, sl in enumerate(blocks):
            # Jp[q] = (W Jproj)[q] R  ->  row-wise R^T (W Jproj)[q]^T, three (3, 3) x (3, n) products
            np.matmul(-R[k].T, WJ[:, :, sl], out=J[:, POINT, sl])
    return J


def chi2_values(rw: np.ndarray) -> np.ndarray:
    """Squared norms (O,) of whitened residuals (3, O)."""
    return rw[0] * rw[0] + rw[1] * rw[1] + rw[2] * rw[2]
