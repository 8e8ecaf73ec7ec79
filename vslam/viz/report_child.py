"""report.html built by a child process started early (`vslam.child_start`): it imports matplotlib and the report's
modules at the lowest priority while the run goes on, so the end of a run waits only for the drawing. The child
reads one run folder from its input, writes that folder's report.html (as `vslam report` does), answers `ok` or
`error: ...`, and exits. Without such a child, or when it fails, the report is written in this process."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path


def write_report(out_dir: str | Path) -> Path:
    """Write report.html of the run folder `out_dir` through the child started early if there is one, else (or if
    it fails) in this process; returns its path."""
    from vslam.child_start import take_report_child

    out = Path(out_dir)
    child = take_report_child()
    if child is not None:
        try:
            child.stdin.write(f"{out.resolve()}\n".encode())
            child.stdin.close()
            answer = child.stdout.readline().decode(errors="replace").strip()
            child.stdout.close()
            child.wait(timeout=60)
        except (OSError, ValueError, subprocess.TimeoutExpired) as exc:
            child.kill()
            answer = f"error: {exc}"
        if answer == "ok" and (out / "report.html").is_file():
            return out / "report.html"
        warnings.warn(f"report child process failed ({answer or 'no answer'}); writing report.html in-process",
                      stacklevel=2)
    from vslam.viz.run_report import write_run_report

    return write_run_report(out)


def main(argv: list[str] | None = None) -> int:
    """Child side: nice by argv[0], import the report's modules, then write the report of the folder read from
    stdin; exits the process (skipping the interpreter's teardown)."""
    args = sys.argv[1:] if argv is None else argv
    if args:
        try:
            os.nice(int(args[0]))
        except (OSError, AttributeError):
            pass
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle; this child ends with its input
    from vslam.viz.run_plots import pyplot
    from vslam.viz.run_report import write_run_report

    pyplot()  # matplotlib and its Agg backend, loaded now
    line = sys.stdin.buffer.readline().decode().strip()
    if line:
        try:
            write_run_report(line)
            answer = "ok"
        except Exception as exc:  # noqa: BLE001 - any failure is reported to the caller, which writes it itself
            answer = f"error: {type(exc).__name__}: {exc}".replace("\n", " ")
        sys.stdout.write(answer + "\n")
        sys.stdout.flush()
    os._exit(0)
