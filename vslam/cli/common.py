"""What the sub-commands share: registering a command, the sequence options, and user errors as VslamError
(printed by `vslam.cli.main` on one line, exit status 2)."""

from __future__ import annotations

import argparse

FORMAT_CHOICES = ("kitti_odometry", "kitti_raw", "euroc", "folder")


def add_command(subparsers: argparse._SubParsersAction, name: str, help: str, description: str,
                **kwargs) -> argparse.ArgumentParser:
    """Register sub-command `name`: its one-line `help` for `vslam --help`, its `description` for `--help`."""
    return subparsers.add_parser(name, help=help, description=description, **kwargs)


def add_sequence_options(p: argparse.ArgumentParser) -> None:
    """--format and --gt, the options of every command that opens a stereo sequence."""
    p.add_argument("--format", choices=FORMAT_CHOICES, default=None, help="force the format instead of detecting it")
    p.add_argument("--gt", metavar="FILE", default=None, help="ground-truth pose file (KITTI, TUM or EuRoC csv)")


def require(condition: bool, message: str) -> None:
    """Raise VslamError(message) unless `condition`: a user error, with the option and the fix in the message."""
    if not condition:
        from vslam.errors import VslamError

        raise VslamError(message)
