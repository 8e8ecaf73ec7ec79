"""One job of a batch, run inside a Dask worker: `vslam run`'s own code (`cli.run.run_sequence`) into
OUT/<config>/<sequence>/, with its progress bar off, and every way it can end turned into a status row:
'ok', 'error' (an exception: its message), 'timeout' (the plan's seconds passed: the run stopped at the next frame
and wrote its outputs), 'interrupted' (the batch was stopped: same). A watchdog ends the worker process itself when
a run does not stop within the grace time after its time-out (a hang inside a frame); the engine then reports the
dead worker as that job's time-out."""

from __future__ import annotations

import os
import threading
import time
import traceback
from pathlib import Path

from vslam.batch.plan import Job

STOP_FILE = "stop"  # in OUT/.batch/: its existence asks every running job to stop at its next frame
TIMEOUT_MARK = "timeout-{}.txt"  # in OUT/.batch/: written by the watchdog before it ends a hung worker
ROW_FILE = "row-{}.json"  # in OUT/.batch/: a finished job's status row and the batch it belongs to


def state_dir(out: str | Path) -> Path:
    """OUT/.batch: the batch's own files (stop request, time-out marks), beside the job folders."""
    return Path(out) / ".batch"


def mark_name(job: Job) -> str:
    """The watchdog's mark file name of `job` (its key with '/' replaced)."""
    return TIMEOUT_MARK.format(job.key.replace("/", "__"))


def row_path(out: str | Path, job: Job) -> Path:
    """Where a finished job leaves its status row (OUT/.batch/row-<config>__<sequence>.json)."""
    return state_dir(out) / ROW_FILE.format(job.key.replace("/", "__"))


def _row_of_batch(out: Path, job: Job, batch_id: str) -> dict | None:
    """The row this job already left in batch `batch_id` (Dask re-runs a task whose result was held by a worker
    that died: the job is not run twice), or None."""
    import json

    try:
        d = json.loads(row_path(out, job).read_text())
    except (OSError, ValueError):
        return None
    return d.get("row") if isinstance(d, dict) and d.get("batch") == batch_id else None


def grace_seconds(timeout_s: float) -> float:
    """Seconds a timed-out run gets to stop at its next frame and write its outputs before its worker is ended."""
    return max(60.0, 0.5 * timeout_s)


class JobStop:
    """The run's stop request (the pipeline reads `requested` between frames): the job's deadline passed, or the
    batch's stop file exists. `signum` None: the pipeline then raises KeyboardInterrupt after its outputs."""

    signum = None

    def __init__(self, stop_file: Path, deadline: float | None):
        self.stop_file = stop_file
        self.deadline = deadline
        self.timed_out = False
        self._next_check = 0.0

    @property
    def requested(self) -> bool:
        """True once the deadline (perf_counter s) passed or the stop file appeared (checked at most every 0.2 s)."""
        now = time.perf_counter()
        if self.deadline is not None and now >= self.deadline:
            self.timed_out = True
            return True
        if now >= self._next_check:
            self._next_check = now + 0.2
            if self.stop_file.exists():
                return True
        return False


def _watchdog(job: Job, out: Path, deadline: float) -> threading.Timer:
    """A daemon timer that writes the job's time-out mark and ends this (worker) process when the run has not
    stopped by `deadline` (perf_counter s)."""
    def fire() -> None:
        try:
            (state_dir(out) / mark_name(job)).write_text(f"{job.key}: no frame finished within the grace time after "
                                                         f"the {job.timeout_s:g} s time-out; worker ended\n")
        finally:
            os._exit(70)

    t = threading.Timer(max(0.0, deadline - time.perf_counter()), fire)
    t.daemon = True
    t.start()
    return t


def job_overrides(job: Job, single_core: bool) -> list[dict]:
    """The config overrides of a job: its configuration's, no progress bar, and with `single_core` the windowed
    bundle adjustment solved in this process instead of a child and no tracking worker threads (the same code and
    the same trajectory, on one core)."""
    extra: dict = {"run": {"progress": False}}
    if single_core:
        extra["frontend"] = {"map": {"ba_process": False}, "tracking": {"worker_threads": False}}
    return [job.config.overrides, extra]


def run_job(job: Job, out_root: str, single_core: bool = True, overwrite: bool = False, batch_id: str = "") -> dict:
    """Run one job into OUT/<config>/<sequence>/ and return its status row (key, config, sequence, status, message,
    seconds), also left in OUT/.batch/ for batch `batch_id` (a second call of the same batch returns it without
    running again); never raises for what the run does (a dead worker is the engine's to report)."""
    from vslam.blas_threads import single_threaded_blas

    single_threaded_blas()  # only effective in a worker that has not loaded numpy yet (LocalCluster sets it anyway)
    from vslam.cli.run import run_sequence

    out = Path(out_root)
    if batch_id:
        done = _row_of_batch(out, job, batch_id)
        if done is not None:
            return done
    if (state_dir(out) / STOP_FILE).exists():  # the batch was stopped before this job started: not run
        return {"key": job.key, "config": job.config.name, "sequence": job.sequence.name, "status": "cancelled",
                "message": "not run: the batch was stopped before it started"}
    t0 = time.perf_counter()
    deadline = None if job.timeout_s is None else t0 + job.timeout_s
    stop = JobStop(state_dir(out) / STOP_FILE, deadline)
    dog = None if deadline is None else _watchdog(job, out, deadline + grace_seconds(job.timeout_s))
    row = {"key": job.key, "config": job.config.name, "sequence": job.sequence.name, "status": "ok", "message": ""}
    try:
        run_sequence(job.sequence.path, str(out / job.config.name / job.sequence.name), job.config.config,
                     job_overrides(job, single_core), job.sequence.format, job.sequence.gt, overwrite, stop)
    except KeyboardInterrupt:
        row["status"] = "timeout" if stop.timed_out else "interrupted"
        row["message"] = (f"stopped after the plan's time-out of {job.timeout_s:g} s (outputs of the frames done "
                          "written)" if stop.timed_out else "the batch was stopped (outputs of the frames done written)")
    except Exception as exc:  # noqa: BLE001 - any failure of one job is its row's, the batch goes on
        from vslam.errors import VslamError

        row["status"] = "error"
        row["message"] = str(exc) if isinstance(exc, VslamError) else \
            f"{type(exc).__name__}: {exc} | " + " / ".join(traceback.format_exc().strip().splitlines()[-3:])
    finally:
        if dog is not None:
            dog.cancel()
    row["seconds"] = round(time.perf_counter() - t0, 3)
    if batch_id:
        from vslam.outputs import write_json_atomic

        write_json_atomic(row_path(out, job), {"batch": batch_id, "row": row})
    return row
