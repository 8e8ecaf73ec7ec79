"""Closed-form 3x3 stack linear algebra against numpy's LAPACK results (the oracle)."""

from __future__ import annotations

import numpy as np

from vslam.geometry.batched_3x3 import (
    cholesky_upper_3x3, condition_number_spd_3x3, eigenvalues_sym_3x3, inverse_3x3, inverse_sym_3x3,
)


def _spd(rng, n=500):
    M = rng.normal(size=(n, 3, 3)) * rng.uniform(0.01, 100.0, (n, 1, 1))
    return M @ np.swapaxes(M, 1, 2) + 1e-3 * np.eye(3)


def test_inverses_match_numpy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(500, 3, 3))
    np.testing.assert_allclose(inverse_3x3(A) @ A, np.broadcast_to(np.eye(3), A.shape), atol=1e-9)
    S = _spd(rng)
    ref = np.linalg.inv(S)
    np.testing.assert_allclose(inverse_sym_3x3(S), ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())


def test_cholesky_matches_numpy():
    S = _spd(np.random.default_rng(1))
    U = cholesky_upper_3x3(S)
    np.testing.assert_allclose(U, np.swapaxes(np.linalg.cholesky(S), 1, 2), rtol=1e-9, atol=1e-12)


def test_eigenvalues_and_condition_match_numpy():
    S = _spd(np.random.default_rng(2))
    ev = np.linalg.eigvalsh(S)
    np.testing.assert_allclose(eigenvalues_sym_3x3(S), ev, rtol=0, atol=1e-12 * ev[:, 2:].max())
    well = ev[:, 0] > 1e-6 * ev[:, 2]
    np.testing.assert_allclose(condition_number_spd_3x3(S[well]), np.linalg.cond(S[well]), rtol=1e-6)
    # Singular (rank 1) and isotropic matrices: infinite and unit condition.
    D = np.zeros((2, 3, 3))
    D[0, 0, 0] = 1.0
    D[1] = 5.0 * np.eye(3)
    np.testing.assert_array_equal(condition_number_spd_3x3(D), [np.inf, 1.0])
