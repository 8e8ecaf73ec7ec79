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
import subprocess
import sys
import threading
import warnings

import numpy as np

from vslam.child_start import receive_message as _receive  # (the worker's name for them)
from vslam.child_start import send_message as _send
from vslam.child_start import enter_child, spawn_bundle_child, take_bundle_child
from vslam.mapping.local_ba import BundleProblem, BundleResult, solve_bundle
from vslam.geometry.camera import StereoCamera

class BundleWorker:
    """A child process solving one bundle adjustment at a time; call `solve` from one thread at a time."""

    def __init__(self, nice: int = 10):
        self._lock = threading.Lock()
        # A child started early by `vslam run` (vslam.child_start) at this nice, else a new one.
        self._proc: subprocess.Popen | None = take_bundle_child(nice)
        if self._proc is not None:
            return
        try:
            self._proc = spawn_bundle_child(nice)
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


def warm_up() -> BundleResult:
    """Solve a small two-keyframe window (eight stereo points seen by both, the second keyframe free): the compiled
    passes load from numba's cache on their first call, which otherwise falls on the run's first BA (0.7-1.3 s of
    wait in its third frame, measured on raw 0001); the child does it while the caller reads its first frames."""
    cam = StereoCamera(fx=500.0, fy=500.0, cx=320.0, cy=240.0, baseline=0.5, width=640, height=480)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-4.0, 4.0, (8, 2)), rng.uniform(5.0, 20.0, 8)]
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 2, 3] = 0.3  # the second keyframe 0.3 m ahead
    meas = [cam.project_stereo(pts - T[:3, 3]) for T in poses]  # (the poses are translations only)
    idx = np.arange(len(pts))
    prob = BundleProblem(np.r_[np.zeros(8, np.int64), np.ones(8, np.int64)], np.r_[idx, idx], np.concatenate(meas),
                         np.ones(16, bool), np.ones(16), np.full(16, 1.5), poses, pts + 0.05, np.array([True, False]))
    return solve_bundle(prob, cam, iterations=3, min_gain=1e-6)


def main(argv: list[str] | None = None) -> int:
    """Child side: lower this process's priority by argv[0] (nice increment), answer requests, and exit the process at
    the end of its input."""
    enter_child(sys.argv[1:] if argv is None else argv)  # (the caller still collects a pending answer on Ctrl-C)
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    warm_up()
    while True:
        try:
            problem, camera, iterations, min_gain = _receive(stdin)
        except EOFError:
            # Every answer is flushed (_send) and the child holds nothing else: skip the interpreter's teardown
            # (0.3-0.5 s with numba loaded), which the caller would otherwise wait for at the end of every run.
            os._exit(0)
        _send(stdout, solve_bundle(problem, camera, iterations=iterations, min_gain=min_gain))


