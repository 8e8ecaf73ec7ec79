"""A run's figures drawn by a child process started early (`vslam.child_start`): it imports matplotlib and the
report modules at the lowest priority while the run goes on, so the end of a run waits only for the drawing (the
imports took 0.7 s of CPU). It answers two requests, one length-prefixed pickle each (`child_start.send_message`):
the evaluator's files of a run with ground truth (`vslam.evaluation.write_results`: metrics.json, plots,
report.md / report.html) and the run's report.html (`vslam.viz.run_report.write_run_report`), and exits at the end
of its input. Without such a child, or when it fails, each is written in this process."""

from __future__ import annotations

import os
import pickle
import sys
import warnings
from pathlib import Path

REQUESTS = ("write_results", "write_run_report")  # what the child runs: nothing else is called from a message


def _function(name: str):
    """The function a request names."""
    if name == "write_results":
        from vslam.evaluation import write_results

        return write_results
    if name == "write_run_report":
        from vslam.viz.run_report import write_run_report

        return write_run_report
    raise ValueError(f"not a report request: {name!r}")


def in_report_child(name: str, *args, **kwargs):
    """`name`(*args, **kwargs) (one of REQUESTS) in the report child started early when there is one and its imports
    are done, else (or if it fails: a warning) in this process; its result."""
    from vslam.child_start import receive_message, report_child, send_message

    child = report_child()
    if child is not None:
        try:
            send_message(child.stdin, (name, args, kwargs))
            status, value = receive_message(child.stdout)
        except (OSError, EOFError, ValueError, pickle.UnpicklingError) as exc:
            status, value = "error", f"{type(exc).__name__}: {exc}"
        if status == "ok":
            return value
        warnings.warn(f"report child process failed ({value}); running {name} in-process", stacklevel=2)
        from vslam.child_start import drop_report_child

        drop_report_child()
    return _function(name)(*args, **kwargs)


def write_report(out_dir: str | Path) -> Path:
    """Write report.html of the run folder `out_dir` (as `vslam report` does), through the report child when there
    is one; returns its path."""
    in_report_child("write_run_report", str(Path(out_dir).resolve()))
    return Path(out_dir) / "report.html"  # as the caller named the folder (the child was given it absolute)


def main(argv: list[str] | None = None) -> int:
    """Child side: nice by argv[0], import the report's modules, then answer requests until the end of the input,
    where it exits the process (skipping the interpreter's teardown)."""
    from vslam.child_start import READY, enter_child, receive_message, send_message

    enter_child(sys.argv[1:] if argv is None else argv)
    from vslam.viz.run_plots import pyplot

    pyplot()  # matplotlib and its Agg backend, loaded now
    functions = {name: _function(name) for name in REQUESTS}
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    try:
        send_message(stdout, READY)
        while True:
            try:
                name, a, kw = receive_message(stdin)
            except EOFError:
                break
            try:
                answer = ("ok", functions[name](*a, **kw))
            except Exception as exc:  # noqa: BLE001 - any failure goes to the caller, which then runs it itself
                answer = ("error", f"{type(exc).__name__}: {exc}")
            send_message(stdout, answer)
    except OSError:  # the caller dropped this child (closed its pipes) or is gone: nothing to say to anyone
        pass
    os._exit(0)
