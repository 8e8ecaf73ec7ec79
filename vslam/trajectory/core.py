"""The Trajectory type: N timestamps (seconds) and N poses T_w_c (N, 4, 4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.se3 import se3_inverse


@dataclass
class Trajectory:
    """Timestamps (N,) in seconds and poses (N, 4, 4) T_w_c mapping camera to world coordinates."""

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise VslamError(
                f"trajectory has {len(self.timestamps)} timestamps but {len(self.poses)} poses; "
                "give one timestamp per pose"
            )

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        """Camera centres (N, 3) in world coordinates, metres."""
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """Camera-to-world rotations (N, 3, 3)."""
        return self.poses[:, :3, :3]

    def path_lengths(self) -> np.ndarray:
        """Cumulative distance (N,) travelled along the positions, metres, starting at 0."""
        steps = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def subset(self, indices: np.ndarray) -> "Trajectory":
        """The trajectory restricted to the given indices (or boolean mask)."""
        return Trajectory(self.timestamps[indices], self.poses[indices])

    def transformed(self, T_a_w: np.ndarray, scale: float = 1.0) -> "Trajectory":
        """Poses re-expressed in frame a: T_a_c = T_a_w @ T_w_c, positions scaled by `scale` first."""
        P = self.poses.copy()
        P[:, :3, 3] *= scale
        return Trajectory(self.timestamps.copy(), np.asarray(T_a_w) @ P)

    def relative_to_first(self) -> "Trajectory":
        """Poses re-expressed so that the first pose is the identity."""
        return self.transformed(se3_inverse(self.poses[0]))
