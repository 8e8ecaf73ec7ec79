"""The interface every dataset format implements: a Sequence of StereoFrames with a camera."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.trajectory.core import Trajectory


@dataclass
class StereoFrame:
    """One rectified stereo pair: frame index, timestamp in seconds, uint8 grey left and right H x W images."""

    index: int
    timestamp: float
    left: np.ndarray
    right: np.ndarray


class Sequence(ABC):
    """A stereo sequence on disk: len(), indexing and iteration give rectified StereoFrames."""

    format: str = "unknown"
    camera: StereoCamera
    ground_truth: Trajectory | None = None

    @abstractmethod
    def __len__(self) -> int:
        """Number of stereo frames."""

    @abstractmethod
    def timestamps(self) -> np.ndarray:
        """Timestamps (N,) of all frames in seconds."""

    @abstractmethod
    def load(self, index: int) -> StereoFrame:
        """Read, convert and rectify frame `index` (0-based)."""

    def __getitem__(self, index: int) -> StereoFrame:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range for a sequence of {n} frames")
        return self.load(index)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.load(i)
