"""Loop events: verified loops are accepted only after consecutive keyframes agree on them (ORB-SLAM's consistency
check), and an accepted event re-optimises the pose graph only while its loop edges disagree with the estimate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.geometry.se3 import se3_inverse, se3_log
from vslam.loop.detector import LoopConstraint


@dataclass
class LoopEventParams:
    """Consistency and re-optimisation rules of loop events (keyframe counts, chi-square units)."""

    consistent_detections: int = 3  # a loop is accepted once this many keyframes (at most `gap` apart) detected
    # loops to candidates at most `gap` keyframes apart; the earlier ones of the run are accepted with it
    gap: int = 3
    reoptimize_chi2: float = 22.46  # chi2(6) 99.9 %: an accepted loop edge whose whitened squared error at the
    # current estimate is below this adds nothing now (kept for the final optimisation, no re-solve)


class LoopEvents:
    """Groups the detector's loops by consecutive query keyframes and releases them once a group is consistent."""

    def __init__(self, params: LoopEventParams | None = None) -> None:
        self.params = params or LoopEventParams()
        self._pending: list[LoopConstraint] = []
        self._queries: set[int] = set()
        self._confirmed = False
        self._last_i: int | None = None
        self._last_j: int | None = None
        self.n_events = 0  # groups that reached consistency
        self.n_dropped = 0  # verified loops never confirmed by their neighbours

    def push(self, kf_id: int, loops: list[LoopConstraint]) -> list[LoopConstraint]:
        """Loops of query keyframe `kf_id` (possibly none) in; the loops accepted now out (i older, j = query)."""
        gap = self.params.gap
        if self._last_j is not None and kf_id - self._last_j > gap:
            self._reset()
        if not loops:
            return []
        best = max(loops, key=lambda c: c.inliers)
        consistent = self._last_i is not None and abs(best.i - self._last_i) <= gap
        if not consistent:
            self._reset()
        self._last_i, self._last_j = best.i, kf_id
        if self._confirmed:
            return list(loops)
        self._pending.extend(loops)
        self._queries.add(kf_id)
        if len(self._queries) >= self.params.consistent_detections:
            self._confirmed = True
            self.n_events += 1
            out, self._pending = self._pending, []
            return out
        return []

    def push_many(self, loops: list[LoopConstraint]) -> list[LoopConstraint]:
        """push() for loops of several query keyframes at once (the detector's flush), in query order."""
        out: list[LoopConstraint] = []
        for j in sorted({c.j for c in loops}):
            out.extend(self.push(j, [c for c in loops if c.j == j]))
        return out

    def _reset(self) -> None:
        """Forget the current group (its unconfirmed loops are dropped)."""
        self.n_dropped += len(self._pending)
        self._pending, self._queries = [], set()
        self._confirmed = False
        self._last_i = self._last_j = None


def loop_chi2(loops: list[LoopConstraint], pose_of: dict[int, np.ndarray]) -> np.ndarray:
    """Whitened squared errors e^T Omega e (L,) of loop edges at poses T_w_kf (kf id -> 4x4), e = Log(Z^-1 X_i^-1 X_j)
    in [rotation, translation] order."""
    if not loops:
        return np.zeros(0)
    Z = np.array([c.T_ij for c in loops])
    Xi = np.array([pose_of[c.i] for c in loops])
    Xj = np.array([pose_of[c.j] for c in loops])
    e = se3_log(se3_inverse(Z) @ se3_inverse(Xi) @ Xj)
    info = np.array([0.5 * (c.information + c.information.T) for c in loops])
    return np.einsum("ni,nij,nj->n", e, info, e)
