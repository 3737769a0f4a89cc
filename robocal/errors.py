"""The one exception type for a user's mistake, shared by every part and the CLI."""

from __future__ import annotations


class UsageError(Exception):
    """A user's mistake (a missing path, a bad option, a taken port, a corrupt checkpoint).

    The CLI prints its message as one line, with no traceback, and exits with code 2. Raise it
    from library code only where the cause is the caller's input, never for a bug.
    """
