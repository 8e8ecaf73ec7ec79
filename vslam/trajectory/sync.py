"""Timestamp association of two trajectories, as evo's sync.associate_trajectories does."""

from __future__ import annotations

import numpy as np

from vslam.errors import VslamError
from vslam.trajectory.core import Trajectory


def associate(t_ref: np.ndarray, t_est: np.ndarray, max_diff: float = 0.01, offset: float = 0.0):
    """Index pairs (i_ref, i_est) matching each est stamp (+offset) to its nearest ref stamp within max_diff s.

    Like evo: for every estimate stamp the closest reference stamp is chosen; pairs further apart than
    max_diff are dropped, and each reference index is used at most once (first come, in estimate order).
    """
    t_ref = np.asarray(t_ref, dtype=np.float64)
    t_est = np.asarray(t_est, dtype=np.float64) + offset
    order = np.argsort(t_ref, kind="stable")
    ts = t_ref[order]
    pos = np.clip(np.searchsorted(ts, t_est), 1, max(len(ts) - 1, 1))
    left = np.clip(pos - 1, 0, len(ts) - 1)
    right = np.clip(pos, 0, len(ts) - 1)
    pick = np.where(np.abs(ts[left] - t_est) <= np.abs(ts[right] - t_est), left, right)
    diff = np.abs(ts[pick] - t_est)
    ok = diff <= max_diff
    i_est = np.nonzero(ok)[0]
    i_ref = order[pick[ok]]
    _, first = np.unique(i_ref, return_index=True)
    keep = np.sort(first)
    return i_ref[keep], i_est[keep]


def associate_trajectories(
    ref: Trajectory, est: Trajectory, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[Trajectory, Trajectory]:
    """The two trajectories restricted to their associated poses, in matching order."""
    i_ref, i_est = associate(ref.timestamps, est.timestamps, max_diff, offset)
    if len(i_ref) == 0:
        raise VslamError(
            f"no timestamps of the two trajectories lie within {max_diff} s of each other; check that both use "
            "the same clock and unit (seconds), or raise --max-time-diff"
        )
    return ref.subset(i_ref), est.subset(i_est)
