"""The `vslam` command line: one sub-command module each, errors printed on one line with exit status 2."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from vslam import __version__
from vslam.errors import VslamError

# name -> module under vslam.cli; each module has `add_parser(subparsers)` and `main(args) -> int`.
COMMANDS = {
    "run": "run",
    "info": "info",
    "eval": "evaluate",
    "optimize": "optimize",
    "calibrate": "calibrate",
    "mesh": "mesh",
    "report": "report",
    "batch": "batch",
    "leaderboard": "leaderboard",
}


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser; `vslam --help` and `vslam CMD --help` are the manual."""
    parser = argparse.ArgumentParser(
        prog="vslam",
        description="Stereo visual graph-SLAM: run on stereo sequences, optimise pose graphs, evaluate trajectories, "
        "calibrate stereo rigs.",
    )
    parser.add_argument("--version", action="version", version=f"vslam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        try:
            mod = importlib.import_module(f"vslam.cli.{module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"vslam.cli.{module}":
                raise
            continue
        p = mod.add_parser(sub)
        p.set_defaults(_handler=mod.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_handler", None) is None:
        parser.print_help()
        return 1
    try:
        return int(args._handler(args) or 0)
    except VslamError as exc:
        print(f"vslam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        # 128 + the signal's number, as a shell reports a process ended by it (Ctrl-C: 130, SIGTERM: 143).
        signum = getattr(exc, "signum", signal.SIGINT)
        print(f"vslam: interrupted ({signal.Signals(signum).name}); results written so far are kept",
              file=sys.stderr)
        return 128 + int(signum)


def exit_fast(status: int) -> None:
    """End the process with `status` without the interpreter's teardown of its modules (0.7-1.0 s with numba,
    OpenCV, GTSAM and matplotlib loaded, measured): atexit handlers are run and the standard streams flushed first.
    Only when no other non-daemon thread is alive (nothing left to join); otherwise the usual sys.exit."""
    import atexit
    import os
    import threading

    if any(t is not threading.main_thread() and t.is_alive() and not t.daemon for t in threading.enumerate()):
        sys.exit(status)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or a broken pipe: nothing more can reach it
            pass
    os._exit(status)


def entry() -> None:
    """The `vslam` console script and `python -m vslam`: main() on sys.argv, then exit_fast with its status."""
    exit_fast(main())


if __name__ == "__main__":
    entry()
