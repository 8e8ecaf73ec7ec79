"""`vslam leaderboard DIR...`: the leaderboard (csv, md, html) of existing batch outputs or run folders."""

from __future__ import annotations

import argparse

from vslam.cli.common import add_command


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `vslam leaderboard`."""
    p = add_command(
        subparsers, "leaderboard",
        help="build the leaderboard (csv, md, html) of batch outputs or run folders",
        description="Read every run under DIR (a `vslam batch` output: its jobs.json and peers/; or any folder "
        "holding `vslam run` outputs, each a folder with summary.json, named <config>/<sequence>) and write "
        "leaderboard.csv, leaderboard.md and leaderboard.html (a sortable self-contained page with links to each "
        "run's report and a plot of APE per sequence) into -o (default: the first DIR). With several DIRs each "
        "configuration is prefixed by its DIR's name.",
    )
    p.add_argument("dirs", metavar="DIR", nargs="+", help="batch output or folder of run folders")
    p.add_argument("-o", "--output", metavar="OUT", default=None, help="where to write (default: the first DIR)")
    return p


def main(args: argparse.Namespace) -> int:
    """Write the leaderboard and print where it is."""
    from pathlib import Path

    from vslam.batch.leaderboard import collect_rows, write_leaderboard

    dirs = [Path(d) for d in args.dirs]
    rows = collect_rows(dirs)
    paths = write_leaderboard(Path(args.output) if args.output else dirs[0], rows)
    print(f"{len(rows)} rows")
    for name in ("md", "html", "csv"):
        print(f"  {paths[name]}")
    return 0
