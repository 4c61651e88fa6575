"""User-facing errors.

A ``UserError`` is a problem with the user's input or environment. The command line prints its
message as one line (no traceback unless ``--debug``) and exits with status 2. Anything else that
escapes a stage is a bug and exits with status 1.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """A one-line, actionable error about user input. Name the file and what is wrong."""

    exit_code = 2

    def __init__(self, message: str, path: Path | str | None = None):
        if path is not None:
            message = f"{path}: {message}"
        super().__init__(message)
