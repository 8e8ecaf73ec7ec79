"""The one exception type for errors a user can cause (bad paths, bad calibration, bad input)."""


class VslamError(Exception):
    """A user-facing error: the message names the file or input at fault and how to fix it."""
