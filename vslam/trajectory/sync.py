"""Timestamp association of two trajectories, as evo's sync.associate_trajectories does."""

from __future__ import annotations

import numpy as np

from vslam.errors import VslamError
from vslam.trajectory.core import Trajectory


def nearest_stamps(base: np.ndarray, other: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """(i_base, i_other): for each base stamp the nearest other stamp within max_diff (ties to the earlier one)."""
    if len(base) == 0 or len(other) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.argsort(other, kind="stable")
    ts = other[order]
    hi = np.clip(np.searchsorted(ts, base, side="right"), 0, len(ts) - 1)
    lo = np.clip(hi - 1, 0, len(ts) - 1)
    # Differences computed as evo does (upper - stamp, stamp - lower) so that boundary cases agree bit for bit.
    d_hi = ts[hi] - base
    d_lo = np.where(hi > 0, base - ts[lo], np.inf)
    pick_hi = (d_hi <= max_diff) & (d_hi < d_lo)
    pick_lo = ~pick_hi & (d_lo <= max_diff) & (d_lo <= d_hi)
    # A stamp past the last one gives d_hi < 0 at the clamped last index: only accept it within max_diff, as evo.
    in_range = (base >= ts[0] - max_diff) & (base <= ts[-1] + max_diff)
    ok = (pick_hi | pick_lo) & in_range
    idx = np.where(pick_hi, hi, lo)
    i_base = np.nonzero(ok)[0]
    return i_base, order[idx[ok]]


def associate(t_ref: np.ndarray, t_est: np.ndarray, max_diff: float = 0.01, offset: float = 0.0):
    """Index pairs (i_ref, i_est) of stamps within max_diff s, est shifted by +offset s, exactly as evo does it.

    As evo's sync.associate_trajectories (nearest_time): the trajectory with fewer stamps (est when equal) is
    the base; each base stamp is paired with the nearest stamp of the other within max_diff (ties go to the
    earlier stamp). A stamp of the longer trajectory may be used by several base stamps. Pairs come in base order.
    """
    t_ref = np.asarray(t_ref, dtype=np.float64)
    t_est = np.asarray(t_est, dtype=np.float64)
    if len(t_est) > len(t_ref):
        # evo's "second longer" case: base = ref, offset added to the (longer) est stamps.
        i_ref, i_est = nearest_stamps(t_ref, t_est + offset, max_diff)
    else:
        i_est, i_ref = nearest_stamps(t_est, t_ref - offset, max_diff)
    return i_ref, i_est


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
