"""SE(3) maps on one pose (compiled path) against GTSAM's Pose3 and the batched numpy path."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from vslam.geometry.se3 import se3_exp, se3_inverse, se3_log


@pytest.mark.parametrize("scale", [1e-8, 1e-5, 1e-2, 0.5, 3.0])
def test_single_pose_exp_and_inverse_equal_gtsam_and_the_batched_path(scale: float) -> None:
    rng = np.random.default_rng(int(scale * 1e9) % 1000)
    xis = rng.normal(size=(40, 6)) * scale
    batched = se3_exp(xis)
    batched_inv = se3_inverse(batched)
    for xi, T_b, T_b_inv in zip(xis, batched, batched_inv):
        T = se3_exp(xi)
        # GTSAM's Pose3 is [rotation, translation] in the same tangent order.
        np.testing.assert_allclose(T, gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12)
        np.testing.assert_allclose(T, T_b, atol=1e-13)
        if np.linalg.norm(xi[:3]) < np.pi - 1e-3:  # beyond pi the log wraps to the other side
            np.testing.assert_allclose(se3_log(T), xi, atol=1e-9 * max(scale, 1.0))
        inv = se3_inverse(T)
        np.testing.assert_allclose(inv, gtsam.Pose3(T).inverse().matrix(), atol=1e-12)
        np.testing.assert_allclose(inv @ T, np.eye(4), atol=1e-12)
        np.testing.assert_array_equal(se3_inverse(T_b), T_b_inv)
    # A strided view (a pose inside a batch) takes the same path.
    np.testing.assert_array_equal(se3_inverse(batched[3]), batched_inv[3])
    np.testing.assert_array_equal(se3_exp(np.asarray(xis[:, ::1])[5]), se3_exp(xis[5].copy()))
