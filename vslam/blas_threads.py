"""One BLAS / OpenMP thread for the front-end's many small matrix products. Importing this module does not load
numpy, so callers can use it before numpy is imported (the variables are read once, when numpy loads)."""

from __future__ import annotations

import os
from collections.abc import MutableMapping

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas(env: MutableMapping[str, str] | None = None, override: bool = False) -> None:
    """Set the BLAS/OpenMP thread variables of `env` (default os.environ) to 1; unless `override`, a value the user
    chose is kept."""
    env = os.environ if env is None else env
    for var in THREAD_VARIABLES:
        if override:
            env[var] = "1"
        else:
            env.setdefault(var, "1")
