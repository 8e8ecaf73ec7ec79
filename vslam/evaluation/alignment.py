"""Aligning an estimated trajectory to the ground truth: Umeyama SE(3)/Sim(3), first-pose (origin), or none."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.se3 import make_pose, se3_inverse
from vslam.trajectory import Trajectory

ALIGNMENTS = ("none", "se3", "sim3", "origin")


@dataclass
class Alignment:
    """The transform applied to the estimate: p_gt ≈ scale * R p_est + t (world of est -> world of gt)."""

    method: str
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def to_dict(self) -> dict:
        """JSON-ready description: method, scale, 3x3 rotation and translation (m) as nested lists."""
        return {
            "method": self.method,
            "scale": float(self.scale),
            "rotation": np.asarray(self.rotation).tolist(),
            "translation_m": np.asarray(self.translation).tolist(),
        }


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (R, t, s) with dst ≈ s R src + t for points (N, 3) (Umeyama 1991, as evo's geometry module)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2:
        raise VslamError(f"alignment needs two equally sized point sets, got {src.shape} and {dst.shape}")
    n, m = src.shape
    mean_src = src.mean(axis=0)
    mean_dst = dst.mean(axis=0)
    src_c = src - mean_src
    dst_c = dst - mean_dst
    # einsum, not BLAS (dot/matmul): on a busy machine OpenBLAS threads can stall these small products for ms.
    sigma_src = np.einsum("ni,ni->", src_c, src_c) / n
    cov = np.einsum("ni,nj->ij", dst_c, src_c) / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise VslamError(
            f"cannot align: the {n} estimated positions are degenerate (all equal or too few); "
            "use --align origin or --align none"
        )
    s_mat = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s_mat[m - 1, m - 1] = -1.0  # keep a proper rotation (Kabsch)
    R = u @ s_mat @ vt
    scale = float(np.trace(np.diag(d) @ s_mat) / sigma_src) if with_scale else 1.0
    t = mean_dst - scale * (R @ mean_src)
    return R, t, scale


def align_trajectory(gt: Trajectory, est: Trajectory, method: str = "se3") -> tuple[Trajectory, Alignment]:
    """The estimate expressed in the ground-truth world (poses associated 1:1) and the alignment used."""
    if method not in ALIGNMENTS:
        raise VslamError(f"unknown alignment {method!r}; use one of {', '.join(ALIGNMENTS)}")
    if len(gt) != len(est):
        raise VslamError(f"alignment needs associated trajectories of equal length, got {len(gt)} and {len(est)}")
    if method == "none":
        return Trajectory(est.timestamps.copy(), est.poses.copy()), Alignment("none")
    if method == "origin":
        T = gt.poses[0] @ se3_inverse(est.poses[0])
        return est.transformed(T), Alignment("origin", T[:3, :3].copy(), T[:3, 3].copy(), 1.0)
    R, t, s = umeyama(est.positions, gt.positions, with_scale=(method == "sim3"))
    # Like evo: scale the positions first, then apply the rigid transform; rotations stay orthonormal.
    return est.transformed(make_pose(R, t), scale=s), Alignment(method, R, t, s)
