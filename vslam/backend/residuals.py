"""Between-factor errors e_ij = Log(Z_ij^-1 X_i^-1 X_j) and their analytic Jacobians, vectorised over all edges.

With right perturbations X ⊞ d = X Exp(d):
  X_j ⊞ d_j:  Log(E Exp(d_j)) ≈ e + Jr^-1(e) d_j                      ->  de/dd_j = Jr^-1(e)
  X_i ⊞ d_i:  E' = Z^-1 Exp(-d_i) X_i^-1 X_j = E Exp(-Ad(X_j^-1 X_i) d_i) ->  de/dd_i = -Jr^-1(e) Ad(X_j^-1 X_i)
where E = Z^-1 X_i^-1 X_j and Jr is the right Jacobian of the group (SE(3) [omega, v] or SE(2) [vx, vy, theta]).
"""

from __future__ import annotations

import numpy as np

from vslam.backend import graph_kernels
from vslam.backend.fast_se3 import se3_exp_fast
from vslam.geometry.jacobians import se2_right_jacobian_inverse, se3_right_jacobian_inverse
from vslam.geometry.se2 import se2_adjoint, se2_exp, se2_inverse, se2_log
from vslam.geometry.se3 import se3_adjoint, se3_exp, se3_inverse, se3_log


class Group:
    """The Lie-group operations a pose graph needs, for SE(3) (dim=3) or SE(2) (dim=2)."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        if dim == 3:
            self.exp, self.log, self.inverse, self.adjoint = se3_exp, se3_log, se3_inverse, se3_adjoint
            self.jr_inverse = se3_right_jacobian_inverse
            self._exp_stack = se3_exp_fast  # for (N, 6) steps: the same numbers, fewer numpy passes
        else:
            self.exp, self.log, self.inverse, self.adjoint = se2_exp, se2_log, se2_inverse, se2_adjoint
            self.jr_inverse = se2_right_jacobian_inverse
            self._exp_stack = se2_exp

    def retract(self, poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Poses X ⊞ d = X Exp(d) for poses (N, d, d) and tangent steps (N, k)."""
        delta = np.asarray(delta, dtype=np.float64)
        m = self.dim + 1
        return poses @ self._exp_stack(delta.reshape(-1, delta.shape[-1])).reshape(delta.shape[:-1] + (m, m))

    def retract_nodes(self, poses: np.ndarray, nodes: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """A copy of poses (N, d, d) with poses[nodes] moved to X ⊞ d for steps delta (len(nodes), k): one compiled
        pass (`graph_kernels`), the same numbers as `retract` to rounding (sphere2500: 0.1 vs 1.1 ms)."""
        out = np.array(poses, dtype=np.float64, order="C")
        kernel = graph_kernels.se3_retract if self.dim == 3 else graph_kernels.se2_retract
        kernel(out, np.ascontiguousarray(nodes, dtype=np.int64), np.ascontiguousarray(delta, dtype=np.float64), out)
        return out


def between_errors(
    group: Group, poses: np.ndarray, i: np.ndarray, j: np.ndarray, Z_inv: np.ndarray
) -> np.ndarray:
    """Errors e (E, k) = Log(Z^-1 X_i^-1 X_j) for node index arrays i, j (E,) and inverse measurements (E, d, d)."""
    return group.log(Z_inv @ (group.inverse(poses[i]) @ poses[j]))


def between_errors_and_jacobians(
    group: Group, poses: np.ndarray, i: np.ndarray, j: np.ndarray, Z_inv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Errors e (E, k) and Jacobians de/dd_i, de/dd_j (E, k, k) w.r.t. right perturbations of X_i and X_j."""
    Xi, Xj = poses[i], poses[j]
    D = group.inverse(Xi) @ Xj  # X_i^-1 X_j
    e = group.log(Z_inv @ D)
    Jj = group.jr_inverse(e)
    Ji = -Jj @ group.adjoint(group.inverse(D))  # Ad(X_j^-1 X_i)
    return e, Ji, Jj


def between_errors_and_jacobian_factors(
    group: Group, poses: np.ndarray, i: np.ndarray, j: np.ndarray, Z_inv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Errors e (E, k), Jj = Jr^-1(e) and Ad = Ad(X_j^-1 X_i) (E, k, k), so that de/dd_i = -Jj Ad (saves a product)."""
    D = group.inverse(poses[i]) @ poses[j]
    e = group.log(Z_inv @ D)
    return e, group.jr_inverse(e), group.adjoint(group.inverse(D))
