"""Closed-form linear algebra on stacks of 3x3 matrices (N, 3, 3): one vectorised pass instead of a LAPACK call
per matrix, which dominates numpy's batched inv/cholesky/cond at the front-end's sizes (thousands of points)."""

from __future__ import annotations

import numpy as np


def inverse_3x3(A: np.ndarray) -> np.ndarray:
    """Inverses (N, 3, 3) of general 3x3 matrices by the adjugate."""
    r0, r1, r2 = A[:, 0], A[:, 1], A[:, 2]
    c0, c1, c2 = np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)
    det = np.einsum("ni,ni->n", r0, c0)
    return np.stack([c0, c1, c2], axis=2) / det[:, None, None]


def inverse_sym_3x3(S: np.ndarray) -> np.ndarray:
    """Inverses (N, 3, 3) of symmetric 3x3 matrices by the adjugate (reads the upper triangle)."""
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    d, e, f = S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    inv_det = 1.0 / (a * A + b * B + c * C)
    out = np.empty_like(S)
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = A, B, C
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = B, D, E
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = C, E, F
    return out * inv_det[:, None, None]


def cholesky_upper_3x3(A: np.ndarray) -> np.ndarray:
    """Upper-triangular U (N, 3, 3) with U^T U = A for symmetric positive-definite 3x3 matrices (reads the lower
    triangle, as np.linalg.cholesky)."""
    l00 = np.sqrt(A[:, 0, 0])
    l10 = A[:, 1, 0] / l00
    l20 = A[:, 2, 0] / l00
    l11 = np.sqrt(A[:, 1, 1] - l10 * l10)
    l21 = (A[:, 2, 1] - l20 * l10) / l11
    l22 = np.sqrt(A[:, 2, 2] - l20 * l20 - l21 * l21)
    U = np.zeros_like(A)
    U[:, 0, 0], U[:, 0, 1], U[:, 0, 2] = l00, l10, l20
    U[:, 1, 1], U[:, 1, 2] = l11, l21
    U[:, 2, 2] = l22
    return U


def eigenvalues_sym_3x3(A: np.ndarray) -> np.ndarray:
    """Eigenvalues (N, 3), ascending, of symmetric 3x3 matrices (trigonometric closed form; absolute accuracy
    about 1e-15 times the largest eigenvalue)."""
    a, b, c = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
    d, e, f = A[:, 0, 1], A[:, 1, 2], A[:, 0, 2]
    q = (a + b + c) / 3.0
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * (d * d + e * e + f * f)
    p = np.sqrt(p2 / 6.0)
    safe = np.where(p > 0, p, 1.0)
    # B = (A - q I) / p; r = det(B) / 2 = cos(3 phi)
    ba, bb, bc = (a - q) / safe, (b - q) / safe, (c - q) / safe
    bd, be, bf = d / safe, e / safe, f / safe
    det_b = ba * (bb * bc - be * be) - bd * (bd * bc - be * bf) + bf * (bd * be - bb * bf)
    phi = np.arccos(np.clip(det_b / 2.0, -1.0, 1.0)) / 3.0
    l_max = q + 2.0 * p * np.cos(phi)
    l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l_mid = 3.0 * q - l_max - l_min
    out = np.stack([l_min, l_mid, l_max], axis=1)
    out[p == 0] = q[p == 0, None]
    return out


def condition_number_spd_3x3(A: np.ndarray) -> np.ndarray:
    """Condition numbers (N,) of symmetric positive semi-definite 3x3 matrices (inf when singular)."""
    ev = eigenvalues_sym_3x3(A)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ev[:, 0] > 0, ev[:, 2] / np.where(ev[:, 0] > 0, ev[:, 0], 1.0), np.inf)
