"""Information matrices of edges: the positive-definiteness check, the repair by eigenvalue projection, and the
square-root factor that whitens errors (so that a cost can only be non-negative).

A k x k information matrix Ω (k = 6 for SE(3), 3 for SE(2)) is accepted as positive definite when it is finite,
symmetric (to 1e-9 of its largest entry) and its smallest eigenvalue exceeds PD_TOLERANCE times its largest:
below that a double-precision Cholesky factor carries no digit of the smallest direction. parking-garage's
matrices reach 3.7e-10 and are accepted as they are. A matrix that fails only the eigenvalue test is repaired
by projecting it onto the positive definite cone: its eigenvalues floored at REPAIR_FLOOR times the largest
(Ω' = V max(λ, floor λ_max) V^T, the nearest such matrix in the Frobenius norm). One without a positive
eigenvalue cannot be repaired.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

PD_TOLERANCE = 1e-12  # smallest / largest eigenvalue at or below this: not positive definite
REPAIR_FLOOR = 1e-6  # repaired eigenvalues are at least this times the largest
SYMMETRY_TOLERANCE = 1e-9  # |Ω - Ω^T| above this times max |Ω|: not symmetric


@dataclass(frozen=True)
class InformationCheck:
    """Per-edge verdicts (E,) on information matrices: non-finite, asymmetric, not PD (repairable), unrepairable
    (no positive eigenvalue, or non-finite or asymmetric), and the smallest / largest eigenvalue ratio."""

    not_finite: np.ndarray
    asymmetric: np.ndarray
    not_positive_definite: np.ndarray
    unrepairable: np.ndarray
    eigenvalue_ratio: np.ndarray

    @property
    def ok(self) -> bool:
        """Whether every matrix is usable as it is."""
        return not (self.not_positive_definite.any() or self.unrepairable.any())


def check_information(information: np.ndarray) -> InformationCheck:
    """Check information matrices (E, k, k): finite, symmetric, positive definite (one batched eigvalsh)."""
    info = np.asarray(information, dtype=np.float64)
    E = len(info)
    not_finite = ~np.all(np.isfinite(info.reshape(E, -1)), axis=1)
    scale = np.max(np.abs(info.reshape(E, -1)), axis=1, initial=0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        asym = np.max(np.abs(info - np.swapaxes(info, 1, 2)).reshape(E, -1), axis=1, initial=0.0)
        asymmetric = ~not_finite & (asym > SYMMETRY_TOLERANCE * scale)
    usable = ~not_finite & ~asymmetric
    # Eigenvalues of the matrices scaled to unit largest entry: entries near the float limit must not overflow.
    lam = np.zeros((E, info.shape[-1]))
    if usable.any():
        unit = info[usable] / np.where(scale[usable] > 0, scale[usable], 1.0)[:, None, None]
        lam[usable] = np.linalg.eigvalsh(0.5 * (unit + np.swapaxes(unit, 1, 2)))
    lam_max = lam[:, -1]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(lam_max > 0, lam[:, 0] / np.where(lam_max > 0, lam_max, 1.0), -np.inf)
    no_positive = usable & (lam_max <= 0)
    not_pd = usable & ~no_positive & (ratio <= PD_TOLERANCE)
    return InformationCheck(not_finite, asymmetric, not_pd, not_finite | asymmetric | no_positive, ratio)


def project_to_positive_definite(information: np.ndarray, floor: float = REPAIR_FLOOR) -> np.ndarray:
    """Nearest matrices (E, k, k) with eigenvalues >= floor x the largest, of symmetric matrices (E, k, k) that
    have a positive eigenvalue (the projection onto the positive definite cone, Frobenius norm)."""
    info = np.asarray(information, dtype=np.float64)
    lam, V = np.linalg.eigh(0.5 * (info + np.swapaxes(info, 1, 2)))
    lam = np.maximum(lam, floor * lam[:, -1:])
    out = (V * lam[:, None, :]) @ np.swapaxes(V, 1, 2)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def sqrt_information(information: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upper-triangular R (E, k, k) with Ω = R^T R of information matrices (E, k, k), and a mask (E,) of those
    whose factor failed (a pivot not positive: Ω not positive definite; their rows of R are not meaningful).

    Row-by-row Cholesky in one compiled pass over the edges (parking-garage's 6275 6x6 matrices: 0.1 ms, against
    ~1-3 ms for the same arithmetic vectorised over the edges in numpy and 3.2 ms for np.linalg.cholesky)."""
    A = np.ascontiguousarray(information, dtype=np.float64)
    R = np.zeros(A.shape)
    failed = np.zeros(A.shape[0], dtype=bool)
    _cholesky_upper(A, R, failed)
    return R, failed


@numba.njit(cache=True, nogil=True)
def _cholesky_upper(A: np.ndarray, R: np.ndarray, failed: np.ndarray) -> None:
    """R[n] upper triangular with A[n] = R[n]^T R[n] (A (E, k, k), R zeroed), failed[n] where a pivot is not
    positive (that pivot then taken as 1)."""
    k = A.shape[1]
    for n in range(A.shape[0]):
        for c in range(k):
            # R[c, c:] = (A[c, c:] - sum_{r<c} R[r, c] R[r, c:]) / sqrt(pivot)
            pivot = A[n, c, c]
            for r in range(c):
                pivot -= R[n, r, c] * R[n, r, c]
            if not pivot > 0.0:
                failed[n] = True
                pivot = 1.0
            d = math.sqrt(pivot)
            R[n, c, c] = d
            for cc in range(c + 1, k):
                val = A[n, c, cc]
                for r in range(c):
                    val -= R[n, r, c] * R[n, r, cc]
                R[n, c, cc] = val / d


def not_positive_definite_edges(information: np.ndarray) -> np.ndarray:
    """Indices of the edges whose information matrix (E, k, k) is unusable or not positive definite."""
    check = check_information(information)
    return np.flatnonzero(check.not_positive_definite | check.unrepairable)
