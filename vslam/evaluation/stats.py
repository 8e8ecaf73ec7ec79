"""Summary statistics of an error array, computed exactly as evo's PE.get_all_statistics does."""

from __future__ import annotations

import math

import numpy as np

from vslam.errors import VslamError

STAT_NAMES = ("rmse", "mean", "median", "std", "min", "max", "sse")


def error_statistics(errors: np.ndarray) -> dict[str, float]:
    """rmse, mean, median, std (population), min, max and sse (sum of squares) of errors, in their unit."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise VslamError("no errors to summarise: the trajectories share no pose pairs; check the inputs")
    # Same numpy reductions as evo (np.mean of squares, np.std with ddof=0, ...), so results match bit for bit.
    squared = np.power(e, 2)
    return {
        "rmse": math.sqrt(np.mean(squared)),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
        "sse": float(np.sum(squared)),
    }
