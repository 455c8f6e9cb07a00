"""User-facing errors of the mission layer."""


class RevisitError(RuntimeError):
    """An error a user can act on; the CLI prints its message without a traceback."""
