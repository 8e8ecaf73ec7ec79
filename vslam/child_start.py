"""The bundle-adjustment child process, started before the heavy imports. Importing this module loads nothing but
the standard library, so `vslam run` can start the child first: its own start-up (about 0.7 s of imports, then
the compiled passes loaded from numba's cache) then runs beside the caller's instead of falling on the run's first
bundle adjustment. `vslam.mapping.bundle_worker` talks to the child."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from vslam.blas_threads import single_threaded_blas

_CHILD = "import sys; from vslam.mapping.bundle_worker import main; sys.exit(main())"
_started: dict[int, subprocess.Popen] = {}  # started ahead, by nice increment, until a BundleWorker takes it


def spawn_bundle_child(nice: int) -> subprocess.Popen:
    """Start the child (`vslam.mapping.bundle_worker.main`, at nice + `nice`) with pipes on stdin and stdout;
    OSError when it cannot be started."""
    env = dict(os.environ)
    single_threaded_blas(env, override=True)  # the window's products are small: BLAS threads would only spin
    # The child imports this very vslam, wherever the caller found it (an installed one or a source tree).
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    # (-c rather than -m: the package imports bundle_worker, and runpy warns when it runs an imported module)
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(int(nice))], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, env=env)


def start_bundle_child_early(nice: int) -> None:
    """Start a child now for the next BundleWorker(nice) of this process to take (nothing if one is waiting, or
    when it cannot be started: the worker then starts its own or solves in-process)."""
    if nice in _started and _started[nice].poll() is None:
        return
    try:
        _started[nice] = spawn_bundle_child(nice)
    except OSError:
        pass


def take_bundle_child(nice: int) -> subprocess.Popen | None:
    """The child started early at this nice increment and still running (None if there is none)."""
    proc = _started.pop(nice, None)
    if proc is not None and proc.poll() is not None:
        return None
    return proc


def discard_early_children() -> None:
    """Close every child started early that no worker took (each exits at the end of its input)."""
    for proc in _started.values():
        for stream in (proc.stdin, proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
    _started.clear()
