"""Analytic Jacobians of the between-factor error against central differences, and SE(2) maps against GTSAM."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from vslam.backend.residuals import Group, between_errors, between_errors_and_jacobians
from vslam.geometry.jacobians import (
    se2_right_jacobian,
    se2_right_jacobian_inverse,
    se3_right_jacobian,
    se3_right_jacobian_inverse,
    so3_right_jacobian,
    so3_right_jacobian_inverse,
)
from vslam.geometry.se2 import make_pose2, se2_adjoint, se2_exp, se2_log
from vslam.geometry.se3 import se3_exp, se3_log


def _random_poses(group: Group, n: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    return group.exp(rng.normal(size=(n, 6 if group.dim == 3 else 3)) * scale)


@pytest.mark.parametrize("dim", [3, 2])
@pytest.mark.parametrize("scale", [1.0, 1e-4])
def test_between_jacobians_match_central_differences(dim: int, scale: float) -> None:
    rng = np.random.default_rng(7)
    group = Group(dim)
    k = 6 if dim == 3 else 3
    poses = _random_poses(group, 6, rng)
    i, j = np.array([0, 1, 2]), np.array([3, 4, 5])  # disjoint, so perturbing all i (or j) nodes is per edge
    # Measurements near X_i^-1 X_j so that the error is of size `scale` (covers the small-angle branches).
    Z = group.inverse(poses[i]) @ poses[j] @ group.exp(rng.normal(size=(len(i), k)) * scale)
    Z_inv = group.inverse(Z)
    e, Ji, Jj = between_errors_and_jacobians(group, poses, i, j, Z_inv)
    h = 1e-6
    for which, J in (("i", Ji), ("j", Jj)):
        numeric = np.zeros_like(J)
        for c in range(k):
            d = np.zeros(k)
            d[c] = h
            plus, minus = poses.copy(), poses.copy()
            nodes = i if which == "i" else j
            plus[nodes] = poses[nodes] @ group.exp(d)
            minus[nodes] = poses[nodes] @ group.exp(-d)
            e_plus = between_errors(group, plus, i, j, Z_inv)
            e_minus = between_errors(group, minus, i, j, Z_inv)
            numeric[:, :, c] = (e_plus - e_minus) / (2 * h)
        np.testing.assert_allclose(J, numeric, atol=1e-7)


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e-7, 0.0])
def test_right_jacobians_are_inverse_pairs(scale: float) -> None:
    rng = np.random.default_rng(1)
    w = rng.normal(size=(8, 3)) * scale
    xi = rng.normal(size=(8, 6)) * scale
    x2 = rng.normal(size=(8, 3)) * scale
    eye3, eye6 = np.broadcast_to(np.eye(3), (8, 3, 3)), np.broadcast_to(np.eye(6), (8, 6, 6))
    np.testing.assert_allclose(so3_right_jacobian(w) @ so3_right_jacobian_inverse(w), eye3, atol=1e-12)
    np.testing.assert_allclose(se3_right_jacobian(xi) @ se3_right_jacobian_inverse(xi), eye6, atol=1e-12)
    np.testing.assert_allclose(se2_right_jacobian(x2) @ se2_right_jacobian_inverse(x2), eye3, atol=1e-12)
    # Definition: Log(Exp(xi) Exp(d)) ≈ xi + Jr^-1(xi) d.
    xi = xi * 0.4  # rotation angles below pi, where Log(Exp(xi)) = xi
    d = rng.normal(size=(8, 6)) * 1e-7
    first_order = xi + np.einsum("eab,eb->ea", se3_right_jacobian_inverse(xi), d)
    np.testing.assert_allclose(se3_log(se3_exp(xi) @ se3_exp(d)), first_order, atol=1e-12)


def test_se2_maps_equal_gtsam_pose2() -> None:
    rng = np.random.default_rng(3)
    for v in rng.normal(size=(5, 3)) * 1.5:
        np.testing.assert_allclose(se2_exp(v), gtsam.Pose2.Expmap(v).matrix(), atol=1e-12)
        P = gtsam.Pose2(*v)
        np.testing.assert_allclose(se2_log(make_pose2(*v)), gtsam.Pose2.Logmap(P), atol=1e-12)
        np.testing.assert_allclose(se2_adjoint(P.matrix()), P.AdjointMap(), atol=1e-12)
