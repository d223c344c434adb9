"""User-facing errors: one line that names the file and the problem.

The CLI turns a :class:`DgclocError` into ``error: <message>`` and a non-zero exit,
never a traceback. Library users can catch it like any exception.
"""

from __future__ import annotations

from pathlib import Path


class DgclocError(Exception):
    """A problem with the user's input (file, format, configuration)."""

    def __init__(self, message: str, path: Path | str | None = None):
        self.path = Path(path) if path is not None else None
        super().__init__(f"{path}: {message}" if path is not None else message)
