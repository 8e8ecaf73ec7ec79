"""The Kalman measurement update in Joseph form on a state whose measurement Jacobian touches only some columns."""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve


def joseph_update(P: np.ndarray, cols: np.ndarray, H: np.ndarray, R: np.ndarray, nu: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """One EKF update of covariance P (n, n) with measurement Jacobian H (r, len(cols)) on state columns `cols`
    (zero elsewhere), noise R (r, r) and innovation nu (r,); returns (P+, state correction dx (n,), NIS).

    Joseph form P+ = (I - KH) P (I - KH)^T + K R K^T, evaluated without forming n x n products with I - KH
    (cost O(n^2 r), not O(n^3)) and symmetrised, so P+ stays symmetric positive definite even when K is not the
    exact optimal gain (rounding), which the short form P - K S K^T does not guarantee."""
    PHt = P[:, cols] @ H.T  # (n, r)
    S = H @ PHt[cols] + R
    S = 0.5 * (S + S.T)
    factor = cho_factor(S, lower=True, check_finite=False)
    K = cho_solve(factor, PHt.T, check_finite=False).T  # (n, r)
    nis = float(nu @ cho_solve(factor, nu, check_finite=False))
    AP = P - K @ PHt.T  # (I - KH) P, since H P = PHt^T
    # (I - KH) P (I - KH)^T + K R K^T = AP - (AP H^T - K R) K^T
    P_new = AP - (AP[:, cols] @ H.T - K @ R) @ K.T
    P_new = 0.5 * (P_new + P_new.T)
    return P_new, K @ nu, nis
