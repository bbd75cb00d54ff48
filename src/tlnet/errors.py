"""One error type for bad user input.

Everything a user can get wrong (a missing file, a malformed label line, an unknown
config key) raises :class:`TLNetError` with a one-line message that names the file
(and line) and the problem. The CLI prints that line and exits with status 2 instead
of showing a traceback.
"""

from __future__ import annotations

import os


class TLNetError(Exception):
    """A problem with the user's input, reported as one line."""

    def __init__(self, message: str, path: str | os.PathLike | None = None, line: int | None = None):
        self.path = None if path is None else os.fspath(path)
        self.line = line
        self.problem = message
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(f"{where}{message}")
