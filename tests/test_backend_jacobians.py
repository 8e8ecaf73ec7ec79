"""Analytic Jacobians against central differences, the Jr^-1 series against a Bernoulli reference, the fast SE(3)
maps against the plain ones, and SE(2) maps against GTSAM."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from vslam.backend.edge_blocks import EdgeBlocks
from vslam.backend.fast_se3 import se3_exp_fast, se3_jacobians_inverse_into, se3_log_fast
from vslam.backend.residuals import Group, between_errors, between_errors_and_jacobians
from vslam.geometry.jacobians import (
    se2_right_jacobian,
    se2_right_jacobian_inverse,
    se3_ad,
    se3_right_jacobian,
    se3_right_jacobian_inverse,
    se3_right_jacobian_inverse_into,
    so3_right_jacobian,
    so3_right_jacobian_inverse,
)
from vslam.geometry.se2 import make_pose2, se2_adjoint, se2_exp, se2_log
from vslam.geometry.se3 import se3_exp, se3_inverse, se3_log


def _random_poses(group: Group, n: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    return group.exp(rng.normal(size=(n, 6 if group.dim == 3 else 3)) * scale)


@pytest.mark.parametrize("dim", [3, 2])
@pytest.mark.parametrize("scale", [1.0, 0.03, 1e-4])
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


def _jr_inverse_reference(xi: np.ndarray, terms: int = 40) -> np.ndarray:
    """Oracle: Jr^-1(xi) = sum_n B_n^+ ad^n / n! (Bernoulli numbers, B_1 = +1/2) summed in long double."""
    from fractions import Fraction
    from math import comb, factorial

    bern = [Fraction(1)]
    for m in range(1, terms + 1):
        bern.append(-sum(comb(m + 1, q) * bern[q] for q in range(m)) / (m + 1))
    bern[1] = Fraction(1, 2)
    w, v = xi[:, :3], xi[:, 3:]

    def skew(a: np.ndarray) -> np.ndarray:
        out = np.zeros((len(a), 3, 3), dtype=np.longdouble)
        out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
        out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
        return out

    ad = np.zeros((len(xi), 6, 6), dtype=np.longdouble)
    ad[:, :3, :3] = ad[:, 3:, 3:] = skew(w.astype(np.longdouble))
    ad[:, 3:, :3] = skew(v.astype(np.longdouble))
    power = np.broadcast_to(np.eye(6, dtype=np.longdouble), ad.shape).copy()
    total = np.zeros_like(ad)
    for n in range(terms + 1):
        coeff = np.longdouble(bern[n].numerator) / np.longdouble(bern[n].denominator) / np.longdouble(factorial(n))
        total += coeff * power
        power = np.einsum("eij,ejk->eik", power, ad)
    return total.astype(np.float64)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-3, 0.0099, 0.03, 0.0999, 0.1001, 0.5, 2.0])
def test_se3_jr_inverse_matches_bernoulli_series(angle: float) -> None:
    # Covers the two- and three-term series branches (below 0.01 and 0.1 rad) and the closed form above 0.1 rad,
    # in one batch mixing all of them as well (the branches are chosen per batch and per edge).
    rng = np.random.default_rng(11)
    w = rng.normal(size=(50, 3))
    w *= angle / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-300)
    xi = np.hstack([w, rng.normal(size=(50, 3)) * 10.0])  # translations of 10 m: the lower-left block matters
    J = se3_right_jacobian_inverse(xi)
    np.testing.assert_allclose(J, _jr_inverse_reference(xi), rtol=0, atol=1e-10)
    mixed = np.vstack([xi, xi * 1e-3, xi * 30.0 / max(angle, 1.0)])
    np.testing.assert_allclose(se3_right_jacobian_inverse(mixed)[:50], J, rtol=0, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-3, 0.0099, 0.03, 0.0999, 0.1001, 0.5, 2.0, 3.1])
def test_blockwise_se3_jacobians_match_bernoulli_series(angle: float) -> None:
    # The linearisation's entry-by-entry Jr^-1 and Jl^-1 (series coefficients below 0.1 rad, their closed form
    # above) against the long-double matrix series, written into strided views as `EdgeBlocks` does.
    rng = np.random.default_rng(17)
    w = rng.normal(size=(40, 3))
    w *= angle / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-300)
    xi = np.hstack([w, rng.normal(size=(40, 3)) * 10.0])
    xi = np.vstack([xi, xi * 1e-3])  # one batch mixing both branches
    J = np.full((len(xi), 6, 13), np.nan)
    left = np.full((len(xi), 6, 6), np.nan)
    se3_jacobians_inverse_into(xi, J[:, :, 6:12], left, work=np.full((2, 6, 6, len(xi)), np.nan))
    # Near pi the 40-term series itself is off by ~1e-10: there the geometry module's closed form is the oracle.
    oracle = se3_right_jacobian_inverse if angle > 2.5 else _jr_inverse_reference
    np.testing.assert_allclose(J[:, :, 6:12], oracle(xi), rtol=0, atol=1e-11)
    np.testing.assert_allclose(left, oracle(-xi), rtol=0, atol=1e-11)
    assert np.isnan(J[:, :, :6]).all() and np.isnan(J[:, :, 12]).all()  # nothing outside the view is written


def test_fast_se3_exp_log_and_relative_poses_equal_the_plain_maps() -> None:
    rng = np.random.default_rng(5)
    tangent = np.vstack([
        rng.normal(size=(20, 6)),
        rng.normal(size=(5, 6)) * 1e-7,  # tiny angles: the series branch of d
        np.hstack([np.tile([[0.0, 0.0, np.pi - 1e-4]], (3, 1)), rng.normal(size=(3, 3))]),  # near pi
    ])
    T = se3_exp(tangent)
    np.testing.assert_allclose(se3_exp_fast(tangent), T, rtol=0, atol=1e-14)
    np.testing.assert_allclose(se3_log_fast(T), se3_log(T), rtol=0, atol=1e-12)
    poses = se3_exp(rng.normal(size=(10, 6)) * 2.0)
    i, j = rng.integers(0, 10, 30), rng.integers(0, 10, 30)
    blocks = EdgeBlocks(Group(3), i, j, np.tile(np.eye(4), (30, 1, 1)), np.tile(np.eye(6), (30, 1, 1)))
    np.testing.assert_allclose(blocks.relative_poses(poses), se3_inverse(poses[i]) @ poses[j], rtol=0, atol=1e-12)


def test_se3_left_jacobian_inverse_from_the_right_one() -> None:
    # Jl^-1(xi) = Jr^-1(-xi), computed as Jr^-1(xi) - ad(xi) on the series and the closed-form branches alike.
    rng = np.random.default_rng(12)
    xi = np.vstack([rng.normal(size=(20, 6)) * s for s in (1e-3, 0.05, 1.0)])
    work = np.empty((4, len(xi), 6, 6))
    left = np.empty((len(xi), 6, 6))
    right = se3_right_jacobian_inverse_into(xi, *work, out_left=left)
    np.testing.assert_allclose(right, se3_right_jacobian_inverse(xi), rtol=0, atol=1e-13)
    np.testing.assert_allclose(left, se3_right_jacobian_inverse(-xi), rtol=0, atol=1e-12)


def test_se3_ad_is_the_lie_bracket() -> None:
    # ad(xi) eta = [xi, eta] = [w x eta_w, w x eta_v + v x eta_w] for xi = [w, v] (rotation first).
    rng = np.random.default_rng(13)
    xi, eta = rng.normal(size=(10, 6)), rng.normal(size=(10, 6))
    w, v = xi[:, :3], xi[:, 3:]
    bracket = np.hstack([np.cross(w, eta[:, :3]), np.cross(w, eta[:, 3:]) + np.cross(v, eta[:, :3])])
    np.testing.assert_allclose(np.einsum("eab,eb->ea", se3_ad(xi), eta), bracket, rtol=0, atol=1e-14)
