"""Child processes `vslam run` starts before its heavy imports: the bundle-adjustment child (its own start-up, about
0.7 s of imports and then the compiled passes loaded from numba's cache, runs beside the caller's instead of
falling on the run's first bundle adjustment; `vslam.mapping.bundle_worker` talks to it) and the report child
(imports matplotlib at the lowest priority during the run; `vslam.viz.report_child`). Importing this module loads
nothing but the standard library."""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
from pathlib import Path
from typing import BinaryIO

from vslam.blas_threads import single_threaded_blas

_CHILD = "import sys; from vslam.mapping.bundle_worker import main; sys.exit(main())"
_REPORT_CHILD = "import sys; from vslam.viz.report_child import main; sys.exit(main())"
REPORT_NICE = 19  # the report child imports in the cores' idle time only
_started: dict[int, subprocess.Popen] = {}  # started ahead, by nice increment, until a BundleWorker takes it
_report: list[subprocess.Popen] = []  # the report child started ahead, while it serves this process
_ready: set[int] = set()  # pids of report children whose imports are done
_HEADER = struct.Struct("<Q")  # byte length of the pickled message that follows
READY = "ready"  # the report child's first message: its imports are done


def send_message(stream: BinaryIO, obj: object) -> None:
    """Write one length-prefixed pickled message to a child's (or the parent's) pipe and flush."""
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)))
    stream.write(data)
    stream.flush()


def receive_message(stream: BinaryIO) -> object:
    """Read one length-prefixed pickled message; EOFError when the stream ends."""
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise EOFError("child stream closed")
    (n,) = _HEADER.unpack(head)
    data = stream.read(n)
    if len(data) < n:
        raise EOFError("child stream closed mid-message")
    return pickle.loads(data)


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


def enter_child(argv: list[str]) -> None:
    """A child's first step: lower its priority by argv[0] (nice increment; nothing where the platform has none) and
    ignore Ctrl-C, which reaches the whole process group: the caller handles it, and the child ends with its
    input."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if argv:
        try:
            os.nice(int(argv[0]))
        except (OSError, AttributeError):
            pass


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


def report_child(wait: float = 0.0) -> subprocess.Popen | None:
    """The report child started early, once its imports are done (waiting up to `wait` s for them) and while it
    runs; it serves every request of this process until discard_early_children. None if there is none, or when it
    is not ready (on a loaded machine its lowest priority may have starved it: then it is dropped and the caller
    draws in-process, no later than without it)."""
    if not _report:
        return None
    proc = _report[0]
    if proc.poll() is not None:
        drop_report_child()
        return None
    if proc.pid not in _ready:
        import select

        readable, _, _ = select.select([proc.stdout], [], [], wait)
        try:
            if readable and receive_message(proc.stdout) == READY:
                _ready.add(proc.pid)
        except (OSError, EOFError, ValueError, pickle.UnpicklingError):
            pass
        if proc.pid not in _ready:
            drop_report_child()
            return None
    return proc


def drop_report_child() -> None:
    """Stop using the report child (after a failure): it is closed, and requests run in-process."""
    for proc in _report:
        _close(proc)
    _report.clear()


def _close(proc: subprocess.Popen) -> None:
    """Close a child's pipes: it exits at the end of its input."""
    for stream in (proc.stdin, proc.stdout):
        try:
            stream.close()
        except OSError:
            pass


def discard_early_children() -> None:
    """Close every child started early that nothing took, and the report child (each exits at the end of its
    input)."""
    for proc in [*_started.values(), *_report]:
        _close(proc)
    _started.clear()
    _report.clear()
