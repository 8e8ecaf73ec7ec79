"""`vslam batch PLAN.yaml -o OUT`: every sequence x configuration of a plan as one `vslam run`, on Dask distributed
(this machine or a cluster), then the leaderboard."""

from __future__ import annotations

import argparse
import sys

from vslam.blas_threads import single_threaded_blas
from vslam.cli.common import add_command, require


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `vslam batch`."""
    p = add_command(
        subparsers, "batch",
        help="run many sequences x configurations (Dask, this machine or a cluster) and build a leaderboard",
        description="Run every sequence x configuration of PLAN.yaml as one job: exactly what `vslam run` does, "
        "into OUT/<config>/<sequence>/. The plan lists 'sequences' (paths or globs such as "
        "kitti/dataset/sequences/*, or mappings with path, name, format, gt and peers: {NAME: trajectory file}) and "
        "'configs' (name: {config: base.yaml, overrides: {frontend.features.n_features: 1000}}; a list as a value "
        "sweeps it: one configuration per value), with optional 'overrides' for every configuration and 'timeout' "
        "(seconds per job). Jobs run on Dask distributed: by default a LocalCluster of --workers processes (one per "
        "core), one thread and one BLAS thread each; with --scheduler the same plan runs on any Dask cluster (OUT "
        "must then be a folder every worker can write). A job that raises, whose worker dies, or that passes the "
        "time-out is recorded in its row (OUT/jobs.json) and the others go on. Ctrl-C stops cleanly: running jobs "
        "stop at their next frame and write their outputs, queued ones are cancelled, finished rows are kept "
        "(--resume continues). At the end: OUT/leaderboard.csv, .md and .html (a sortable self-contained page "
        "with links to each job's report and a plot of APE per sequence), with peers' trajectories (KITTI or TUM "
        "files beside a sequence or named in the plan) evaluated as rows of their own. Needs the 'batch' extra: "
        "pip install 'vslam[batch]'.",
    )
    p.add_argument("plan", metavar="PLAN.yaml", help="the plan: sequences and named configurations")
    p.add_argument("-o", "--output", metavar="OUT", required=True, help="output folder (created if missing)")
    p.add_argument("--workers", metavar="N", type=int, default=None,
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run on the Dask cluster at this scheduler address (e.g. tcp://host:8786) instead")
    p.add_argument("--resume", action="store_true",
                   help="skip jobs whose summary.json is complete; re-run the rest (their folders overwritten)")
    p.add_argument("--overwrite", action="store_true", help="run every job again into an OUT holding a batch")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(args: argparse.Namespace) -> int:
    """Run the batch, write the leaderboard, print a line per failed job and where the results are."""
    single_threaded_blas()
    from pathlib import Path

    from vslam.batch.engine import BatchInterrupted, import_distributed, run_batch
    from vslam.batch.plan import load_plan

    require(args.workers is None or args.workers >= 1, f"--workers {args.workers}: give at least 1 worker")
    require(not (args.resume and args.overwrite), "--resume and --overwrite: choose one")
    import_distributed()  # the install hint before any work
    plan = load_plan(args.plan)
    out = Path(args.output)
    try:
        result = run_batch(plan, out, args.workers, args.scheduler, args.resume, args.overwrite,
                           not args.no_progress)
    except BatchInterrupted as exc:
        _finish(out, exc.result.rows, exc.result.seconds, interrupted=True)
        raise
    _finish(out, result.rows, result.seconds, interrupted=False, skipped=len(result.skipped))
    return 0 if all(r["status"] == "ok" for r in result.rows) else 1


def _finish(out, rows: list[dict], seconds: float, interrupted: bool, skipped: int = 0) -> None:
    """Peers evaluated, the leaderboard written, and the summary printed."""
    import json

    from vslam.batch.leaderboard import collect_rows, evaluate_peers, write_leaderboard

    jobs = json.loads((out / "jobs.json").read_text())["jobs"]
    evaluate_peers(out, jobs)
    paths = write_leaderboard(out, collect_rows([out]))
    bad = [r for r in rows if r["status"] != "ok"]
    for r in bad:
        print(f"{r['key']}: {r['status']}: {r['message']}", file=sys.stderr)
    done = len(rows) - len(bad)
    print(f"{done} of {len(jobs)} jobs ok ({skipped} complete already), {len(bad)} failed"
          f"{', interrupted' if interrupted else ''}, {seconds:.1f} s")
    print(f"leaderboard: {paths['md']}\n             {paths['html']}\n             {paths['csv']}")
