"""The exception types for mistakes a user can cause (bad files, bad arguments)."""


class LightfitError(ValueError):
    """A user-facing error: its message is one clear line naming what is wrong.

    The CLI prints ``str(error)`` and exits with ``exit_code``, never with a traceback.
    """

    exit_code = 1


class UsageError(LightfitError):
    """A bad command-line argument or option value (exit status 2, like argparse)."""

    exit_code = 2
