"""The Dask side of `vslam batch`: a LocalCluster of one-thread worker processes (or any cluster by its scheduler
address), the jobs submitted in the plan's order, a progress bar over jobs, `--resume`, clean Ctrl-C, and the
status of every job in OUT/jobs.json. Nothing here schedules: Dask does."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from vslam.batch.job import STOP_FILE, mark_name, run_job, state_dir
from vslam.batch.plan import Job, Plan
from vslam.errors import VslamError

JOBS_FILE = "jobs.json"
INSTALL_HINT = ("vslam batch runs its jobs on Dask distributed, which is not installed: "
                "pip install 'vslam[batch]' (or pip install 'dask[distributed]')")
STOP_WAIT_S = 120.0  # after Ctrl-C, how long running jobs get to stop at their next frame and write their outputs


def import_distributed():
    """The `distributed` module, or the VslamError saying how to install it."""
    try:
        import distributed
    except ImportError:
        raise VslamError(INSTALL_HINT) from None
    return distributed


def run_complete(folder: Path) -> bool:
    """True when a job folder holds a finished run: summary.json readable, not interrupted, not stopped early."""
    try:
        s = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(s, dict) and not s.get("interrupted") and not s.get("stopped")


@dataclass
class BatchResult:
    """The outcome of a batch: a status row per job in the plan's order, the jobs skipped as complete, whether it
    was interrupted, and the wall-clock seconds."""

    rows: list[dict]
    skipped: list[str] = field(default_factory=list)
    interrupted: bool = False
    seconds: float = 0.0


def local_workers(requested: int | None) -> int:
    """Worker processes of the LocalCluster: `requested`, or one per core of this machine."""
    return max(1, requested if requested is not None else (os.cpu_count() or 1))


def start_client(workers: int | None, scheduler: str | None):
    """(Client, LocalCluster or None, single_core): a LocalCluster of `workers` one-thread processes (SIGINT ignored
    in them: Ctrl-C is the driver's to handle), or a Client of the cluster at `scheduler`. single_core: each job
    has one core (workers >= cores here; always on an outside cluster, whose workers are its own business)."""
    distributed = import_distributed()
    import dask

    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise VslamError(f"--scheduler {scheduler}: cannot connect ({exc}); start one with `dask scheduler` "
                             "and `dask worker ADDRESS --nthreads 1` on each machine") from None
        return client, None, True
    from vslam.blas_threads import single_threaded_blas

    single_threaded_blas()  # inherited by the worker processes: one BLAS / OpenMP / OpenCV thread each
    n = local_workers(workers)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
    try:
        with dask.config.set({"distributed.scheduler.allowed-failures": 0, "distributed.worker.daemon": False,
                              "distributed.scheduler.worker-saturation": 1.0}):
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                               dashboard_address=None, memory_limit=0, silence_logs=50)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return distributed.Client(cluster), cluster, n >= (os.cpu_count() or 1)


def _main_thread() -> bool:
    """True in the main thread (signal handlers can only be set there)."""
    import threading

    return threading.current_thread() is threading.main_thread()


def check_output(out: Path, plan: Plan, resume: bool, overwrite: bool) -> None:
    """OUT may be new, empty, or (with --resume / --overwrite) an earlier batch of this plan; VslamError otherwise."""
    if out.exists() and not out.is_dir():
        raise VslamError(f"{out}: exists and is not a folder; choose another -o")
    if resume or overwrite or not out.is_dir():
        return
    held = [j.key for j in plan.jobs if (out / j.key).is_dir() and any((out / j.key).iterdir())]
    if held or (out / JOBS_FILE).exists():
        raise VslamError(f"{out}: holds an earlier batch ({len(held)} job folders); --resume continues it, "
                         "--overwrite runs every job again, or choose another -o")


def write_jobs_file(out: Path, plan: Plan, rows: dict[str, dict]) -> Path:
    """OUT/jobs.json: the plan and each job's status row in the plan's order (jobs not run yet: 'pending')."""
    from vslam.outputs import write_json_atomic

    listed = []
    for j in plan.jobs:
        r = rows.get(j.key) or {"key": j.key, "config": j.config.name, "sequence": j.sequence.name,
                                "status": "pending", "message": ""}
        listed.append(dict(r, peers=dict(j.sequence.peers), sequence_path=j.sequence.path, gt=j.sequence.gt,
                           format=j.sequence.format, max_frames=j.config.max_frames))
    return write_json_atomic(out / JOBS_FILE, {"plan": str(Path(plan.path).resolve()), "jobs": listed})


def _lost_worker_row(job: Job, out: Path, exc: BaseException) -> dict:
    """The status row of a job whose worker died: 'timeout' when the watchdog ended it, else 'crashed'."""
    mark = state_dir(out) / mark_name(job)
    row = {"key": job.key, "config": job.config.name, "sequence": job.sequence.name}
    if mark.exists():
        return dict(row, status="timeout", message=mark.read_text().strip())
    return dict(row, status="crashed", message=f"the worker running it died ({type(exc).__name__}: {exc})"[:400])


def run_batch(plan: Plan, out: str | Path, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, overwrite: bool = False, progress: bool = True,
              job_fn: Callable[..., dict] = run_job) -> BatchResult:
    """Run every job of `plan` not yet complete (with `resume`) on Dask; returns the status rows. Ctrl-C asks the
    running jobs to stop at their next frame (their outputs written), cancels the rest, keeps every finished row and
    re-raises KeyboardInterrupt after OUT/jobs.json is written."""
    out = Path(out)
    check_output(out, plan, resume, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    state = state_dir(out)
    state.mkdir(exist_ok=True)
    for f in [state / STOP_FILE, *state.glob("timeout-*.txt"), *state.glob("row-*.json")]:
        f.unlink(missing_ok=True)
    jobs = plan.jobs
    rows: dict[str, dict] = {}
    skipped = [j.key for j in jobs if resume and run_complete(out / j.key)]
    for k in skipped:
        j = next(j for j in jobs if j.key == k)
        rows[k] = {"key": k, "config": j.config.name, "sequence": j.sequence.name, "status": "ok",
                   "message": "complete already (--resume)"}
    todo = [j for j in jobs if j.key not in rows]
    t0 = time.perf_counter()
    interrupted = False
    write_jobs_file(out, plan, rows)
    if not todo:
        return BatchResult([rows[j.key] for j in jobs], skipped, False, 0.0)
    client, cluster, single_core = start_client(workers, scheduler)
    distributed = import_distributed()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), initial=len(skipped), unit="job", desc="vslam batch", file=sys.stderr,
                   dynamic_ncols=True)
    by_key: dict[str, Job] = {}
    futures = []
    token = f"{os.getpid()}-{time.time_ns()}"
    queue = list(todo)

    def submit_next(n: int) -> list:
        """Submit the next n jobs of the plan's order; their futures."""
        new = []
        for _ in range(min(n, len(queue))):
            j = queue.pop(0)
            f = client.submit(job_fn, j, str(out), single_core, resume or overwrite, token,
                              key=f"vslam-{token}-{j.key}", pure=False, retries=0)
            by_key[f.key] = j
            futures.append(f)
            new.append(f)
        return new

    try:
        # As many jobs in flight as the cluster has worker threads, the next one submitted when one ends: each
        # worker holds only the job it runs (a dying worker takes no other job with it) and a finished job's
        # result is released before another job can land on its worker.
        slots = max(1, sum(client.nthreads().values()))
        try:
            running = distributed.as_completed(submit_next(slots))
            for f in running:
                j = by_key[f.key]
                rows[j.key] = _row_of(f, j, out)
                f.release()  # the result no longer lives on a worker (a dead worker's results are recomputed)
                write_jobs_file(out, plan, rows)
                if bar is not None:
                    bar.update(1)
                    bad = sum(r["status"] != "ok" for r in rows.values())
                    bar.set_postfix(failed=bad, refresh=False)
                for g in submit_next(1):
                    running.add(g)
        except KeyboardInterrupt:
            interrupted = True
            queue.clear()
            _stop_running(client, futures, by_key, rows, out, plan, bar)
    finally:
        if bar is not None:
            bar.close()
        client.close(timeout=30)
        if cluster is not None:
            cluster.close(timeout=30)
    result = BatchResult([rows[j.key] for j in jobs if j.key in rows], skipped, interrupted,
                         time.perf_counter() - t0)
    if interrupted:
        raise BatchInterrupted(result)
    return result


class BatchInterrupted(KeyboardInterrupt):
    """Ctrl-C ended a batch; `result` holds the rows finished (jobs.json and the leaderboard keep them)."""

    def __init__(self, result: BatchResult):
        super().__init__("batch interrupted")
        self.result = result
        self.signum = signal.SIGINT


def _row_of(f, job: Job, out: Path) -> dict:
    """A finished future's status row: the job's own, or the lost worker's / the unexpected exception's."""
    distributed = import_distributed()
    try:
        return f.result()
    except distributed.KilledWorker as exc:
        return _lost_worker_row(job, out, exc)
    except Exception as exc:  # noqa: BLE001 - the job function itself failed (pickling, import on the worker)
        return {"key": job.key, "config": job.config.name, "sequence": job.sequence.name, "status": "error",
                "message": f"{type(exc).__name__}: {exc}"[:400]}


def _stop_running(client, futures, by_key: dict, rows: dict, out: Path, plan: Plan, bar) -> None:
    """After Ctrl-C: the stop file asks running jobs to stop at their next frame (a job that starts after it does
    not run); the jobs no worker holds are cancelled; the rest are awaited (up to STOP_WAIT_S, a second Ctrl-C
    stops waiting) and the rows of those that ran are kept."""
    distributed = import_distributed()
    (state_dir(out) / STOP_FILE).touch()
    pending = [f for f in futures if not f.done()]
    held: set = set()
    try:
        for keys in client.processing().values():
            held.update(keys)
    except Exception:  # noqa: BLE001 - the scheduler may be going down: cancel everything
        pass
    client.cancel([f for f in pending if f.key not in held])
    waiting = [f for f in pending if f.key in held]
    msg = f"vslam batch: stopping: running jobs finish their current frame and write their outputs, " \
          f"{len(pending) - len(waiting)} queued job(s) cancelled"
    (bar.write if bar is not None else print)(msg, file=sys.stderr)
    try:
        done, _ = distributed.wait(waiting, timeout=STOP_WAIT_S)
    except (KeyboardInterrupt, distributed.TimeoutError, TimeoutError):
        done = [f for f in waiting if f.done()]
    for f in done:
        j = by_key[f.key]
        if f.status != "cancelled":
            row = _row_of(f, j, out)
            if row["status"] != "cancelled":
                rows[j.key] = row
    write_jobs_file(out, plan, rows)
