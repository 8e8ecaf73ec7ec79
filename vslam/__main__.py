"""`python -m vslam` runs the command line."""

from vslam.cli import entry

entry()
