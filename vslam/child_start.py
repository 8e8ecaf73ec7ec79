"""Child processes `vslam run` starts before its heavy imports: the bundle-adjustment child (its own start-up, about
0.7 s of imports and then the compiled passes loaded from numba's cache, runs beside the caller's instead of
falling on the run's first bundle adjustment; `vslam.mapping.bundle_worker` talks to it) and the report child
(imports matplotlib at the lowest priority during the run; `vslam.viz.report_child`). Importing this module loads
nothing but the standard library."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from vslam.blas_threads import single_threaded_blas

_CHILD = "import sys; from vslam.mapping.bundle_worker import main; sys.exit(main())"
_REPORT_CHILD = "import sys; from vslam.viz.report_child import main; sys.exit(main())"
REPORT_NICE = 19  # the report child imports in the cores' idle time only
_started: dict[int, subprocess.Popen] = {}  # started ahead, by nice increment, until a BundleWorker takes it
_report: list[subprocess.Popen] = []  # the report child started ahead, until the run's report takes it


def _spawn(code: str, nice: int) -> subprocess.Popen:
    """`python -c code nice` with pipes on stdin and stdout, importing this vslam; OSError if it cannot start."""
    env = dict(os.environ)
    single_threaded_blas(env, override=True)  # the window's products are small: BLAS threads would only spin
    # The child imports this very vslam, wherever the caller found it (an installed one or a source tree).
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    # (-c rather than -m: the package imports bundle_worker, and runpy warns when it runs an imported module)
    return subprocess.Popen([sys.executable, "-c", code, str(int(nice))], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, env=env)


def spawn_bundle_child(nice: int) -> subprocess.Popen:
    """Start the child (`vslam.mapping.bundle_worker.main`, at nice + `nice`) with pipes on stdin and stdout;
    OSError when it cannot be started."""
    return _spawn(_CHILD, nice)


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


def start_report_child_early() -> None:
    """Start the report child now for this process's next report (nothing if it cannot be started: the report
    is then written in-process)."""
    if _report and _report[0].poll() is None:
        return
    try:
        _report[:] = [_spawn(_REPORT_CHILD, REPORT_NICE)]
    except OSError:
        _report.clear()


def take_report_child() -> subprocess.Popen | None:
    """The report child started early and still running (None if there is none)."""
    proc = _report.pop() if _report else None
    return proc if proc is not None and proc.poll() is None else None


def discard_early_children() -> None:
    """Close every child started early that nothing took (each exits at the end of its input)."""
    for proc in [*_started.values(), *_report]:
        for stream in (proc.stdin, proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
    _started.clear()
    _report.clear()
