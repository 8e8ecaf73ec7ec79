"""`python -m vslam` runs the command line."""

import sys

from vslam.cli import main

sys.exit(main())
