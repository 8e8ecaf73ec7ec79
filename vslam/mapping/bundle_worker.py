"""Windowed bundle adjustments solved in a child Python process, so the local mapping shares no interpreter lock
with tracking and runs at a lower OS priority (it fills the cores' idle time first).

The child runs `vslam.mapping.bundle_worker.main` in a fresh interpreter: it reads pickled (problem, camera,
iterations, min_gain) requests from its stdin and writes pickled BundleResults to its stdout, one at a time. Being
a plain child process (not multiprocessing), it never re-imports the caller's main script. If the child cannot be
started or dies, the adjustments are solved in the calling thread instead (same code, same results).
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
import warnings
from pathlib import Path
from typing import BinaryIO

from vslam.blas_threads import single_threaded_blas
from vslam.mapping.local_ba import BundleProblem, BundleResult, solve_bundle
from vslam.geometry.camera import StereoCamera

_HEADER = struct.Struct("<Q")  # byte length of the pickled message that follows


def _send(stream: BinaryIO, obj: object) -> None:
    """Write one length-prefixed pickled message and flush."""
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)))
    stream.write(data)
    stream.flush()


def _receive(stream: BinaryIO) -> object:
    """Read one length-prefixed pickled message; EOFError when the stream ends."""
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise EOFError("bundle worker stream closed")
    (n,) = _HEADER.unpack(head)
    data = stream.read(n)
    if len(data) < n:
        raise EOFError("bundle worker stream closed mid-message")
    return pickle.loads(data)


class BundleWorker:
    """A child process solving one bundle adjustment at a time; call `solve` from one thread at a time."""

    def __init__(self, nice: int = 10):
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        env = dict(os.environ)
        single_threaded_blas(env, override=True)  # the window's products are small: BLAS threads would only spin
        # The child imports this very vslam, wherever the caller found it (an installed one or a source tree).
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        try:
            self._proc = subprocess.Popen(
                # (-c rather than -m: the package imports this module, and runpy warns when it runs an imported one)
                [sys.executable, "-c", "import sys; from vslam.mapping.bundle_worker import main; sys.exit(main())",
                 str(int(nice))],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
            )
        except OSError as exc:
            warnings.warn(f"bundle-adjustment worker process not started ({exc}); solving in-process", stacklevel=2)

    @property
    def alive(self) -> bool:
        """True while the child process is usable."""
        return self._proc is not None and self._proc.poll() is None

    def cpu_seconds(self) -> float:
        """CPU time (s) the child has used so far; 0 when there is none or the platform does not say (Linux:
        /proc/PID/schedstat, nanoseconds)."""
        if not self.alive:
            return 0.0
        try:
            with open(f"/proc/{self._proc.pid}/schedstat") as f:
                return int(f.read().split()[0]) * 1e-9
        except (OSError, ValueError, IndexError):
            return 0.0

    def solve(self, problem: BundleProblem, camera: StereoCamera, iterations: int, min_gain: float) -> BundleResult:
        """solve_bundle(problem, camera, iterations=..., min_gain=...) in the child (blocks until it answers);
        in this thread when the child is gone."""
        with self._lock:
            if self.alive:
                try:
                    _send(self._proc.stdin, (problem, camera, iterations, min_gain))
                    return _receive(self._proc.stdout)
                except (OSError, EOFError, pickle.UnpicklingError) as exc:
                    warnings.warn(f"bundle-adjustment worker process failed ({exc}); solving in-process",
                                  stacklevel=2)
                    self._stop()
            return solve_bundle(problem, camera, iterations=iterations, min_gain=min_gain)

    def _stop(self) -> None:
        """Close the child's stdin (it exits at end of input) and reap it."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            proc.stdin.close()
        except OSError:
            pass
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()

    def close(self) -> None:
        """Stop the child process."""
        with self._lock:
            self._stop()


def main(argv: list[str] | None = None) -> int:
    """Child side: lower this process's priority by argv[0] (nice increment), answer requests, and exit the process at
    the end of its input."""
    args = sys.argv[1:] if argv is None else argv
    # Ctrl-C reaches the whole process group: the caller handles it (and still collects the pending answer); the
    # child ends when its input does.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if args:
        try:
            os.nice(int(args[0]))
        except (OSError, AttributeError):  # no nice on this platform: run at normal priority
            pass
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    while True:
        try:
            problem, camera, iterations, min_gain = _receive(stdin)
        except EOFError:
            # Every answer is flushed (_send) and the child holds nothing else: skip the interpreter's teardown
            # (0.3-0.5 s with numba loaded), which the caller would otherwise wait for at the end of every run.
            os._exit(0)
        _send(stdout, solve_bundle(problem, camera, iterations=iterations, min_gain=min_gain))


