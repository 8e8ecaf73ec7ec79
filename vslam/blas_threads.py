"""One BLAS / OpenMP thread for the front-end's many small matrix products, and one OpenCV thread. Importing this
module does not load numpy, so callers can use it before numpy or cv2 is imported (the variables are read once, when
numpy / OpenCV loads)."""

from __future__ import annotations

import os
from collections.abc import MutableMapping

# OPENCV_FOR_THREADS_NUM=1 is cv2.setNumThreads(1) from the start, for this process and its children: the front-end
# already runs two extraction threads on two cores, and OpenCV's own workers inside ORB (pyramid, blur, FAST) only
# added CPU time (measured on raw 0001: about 4 ms of CPU per frame, the same trajectories).
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")


def single_threaded_blas(env: MutableMapping[str, str] | None = None, override: bool = False) -> None:
    """Set the BLAS/OpenMP/OpenCV thread variables of `env` (default os.environ) to 1; unless `override`, a value the
    user chose is kept."""
    env = os.environ if env is None else env
    for var in THREAD_VARIABLES:
        if override:
            env[var] = "1"
        else:
            env.setdefault(var, "1")
