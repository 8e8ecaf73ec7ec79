"""Loop events: consistency over consecutive keyframes and the 'adds nothing' rule (closed-form oracles)."""

from __future__ import annotations

import numpy as np

from vslam.geometry.se3 import se3_exp
from vslam.loop.detector import LoopConstraint
from vslam.loop.events import LoopEventParams, LoopEvents, loop_chi2


def _loop(i: int, j: int) -> LoopConstraint:
    return LoopConstraint(i, j, np.eye(4), np.eye(6), 100, 1.0)


def test_loops_are_released_once_three_consecutive_keyframes_agree():
    ev = LoopEvents(LoopEventParams(consistent_detections=3, gap=3))
    assert ev.push(50, [_loop(0, 50)]) == []
    assert ev.push(51, []) == []  # a keyframe without a loop inside the gap keeps the group
    assert ev.push(52, [_loop(1, 52)]) == []
    out = ev.push(53, [_loop(3, 53)])
    assert [(c.i, c.j) for c in out] == [(0, 50), (1, 52), (3, 53)]  # the earlier ones come with the third
    assert [(c.i, c.j) for c in ev.push(54, [_loop(4, 54)])] == [(4, 54)]  # confirmed: released at once
    assert ev.n_events == 1 and ev.n_dropped == 0


def test_isolated_or_inconsistent_detections_are_dropped():
    ev = LoopEvents(LoopEventParams(consistent_detections=3, gap=3))
    assert ev.push(40, [_loop(5, 40)]) == []
    assert ev.push(41, [_loop(30, 41)]) == []  # another place: the group restarts
    assert ev.push(48, [_loop(31, 48)]) == []  # too far after the last detection: restarts again
    assert ev.push(60, []) == []
    assert ev.n_events == 0 and ev.n_dropped == 3


def test_push_many_orders_a_flush_by_query():
    ev = LoopEvents(LoopEventParams(consistent_detections=2, gap=3))
    out = ev.push_many([_loop(2, 31), _loop(1, 30)])
    assert [(c.i, c.j) for c in out] == [(1, 30), (2, 31)]


def test_loop_chi2_is_the_whitened_error_of_the_edge():
    xi = np.array([0.01, -0.02, 0.0, 0.1, 0.0, -0.05])  # [rotation, translation]
    Xi = se3_exp(np.array([0.1, 0.2, -0.1, 1.0, 2.0, 3.0]))
    Z = se3_exp(np.array([0.0, 0.05, 0.0, 0.5, 0.0, 4.0]))
    Xj = Xi @ Z @ se3_exp(xi)  # X_i^-1 X_j = Z Exp(xi): the error is exactly xi
    info = np.diag([100.0, 100, 100, 4, 4, 4])
    c = LoopConstraint(0, 1, Z, info, 50, 1.0)
    chi2 = loop_chi2([c], {0: Xi, 1: Xj})
    np.testing.assert_allclose(chi2, [xi @ info @ xi], rtol=1e-9)
    assert loop_chi2([c], {0: Xi, 1: Xi @ Z})[0] < 1e-20
