"""Filter consistency: normalised estimation error squared (NEES) of poses, chi-square bounds for NEES and NIS."""

from __future__ import annotations

import numpy as np

from vslam.geometry.se3 import se3_inverse, se3_log


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Error states (N, 6) [rot rad, trans] d = Log(T_est^-1 T_true): the right perturbation taking the estimate
    to the truth, the quantity the filter's pose covariance describes."""
    return se3_log(se3_inverse(T_est) @ T_true)


def nees(T_est: np.ndarray, T_true: np.ndarray, P: np.ndarray) -> np.ndarray:
    """NEES (N,) d^T P^-1 d of poses T_est (N, 4, 4) against T_true with covariances P (N, 6, 6)."""
    d = pose_errors(T_est, T_true)
    return np.einsum("ni,ni->n", d, np.linalg.solve(P, d[..., None])[..., 0])


def chi2_bounds(dof: np.ndarray | int, probability: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided `probability` interval (lower, upper) of a chi-square variable with `dof` degrees of freedom."""
    from scipy.stats import chi2  # here, not at import: scipy.stats costs about 1 s of start-up to every `vslam run`

    a = 0.5 * (1.0 - probability)
    return chi2.ppf(a, dof), chi2.ppf(1.0 - a, dof)


def share_inside(values: np.ndarray, dof: np.ndarray | int, probability: float = 0.95) -> dict:
    """Shares of `values` inside the two-sided interval and below the one-sided upper `probability` quantile."""
    from scipy.stats import chi2

    lo, hi = chi2_bounds(dof, probability)
    v = np.asarray(values, dtype=np.float64)
    return {"two_sided": float(np.mean((v >= lo) & (v <= hi))),
            "below_upper": float(np.mean(v <= chi2.ppf(probability, dof))),
            "mean": float(np.mean(v)), "n": int(len(v))}
