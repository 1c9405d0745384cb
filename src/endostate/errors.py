"""The one exception type for bad input.

Every check on user input (model files, logs, campaigns, posterior files)
raises :class:`EndostateInputError` with a single line that names the file, the
row or key, and what was expected. The command line prints that line and exits
with status 2; it never shows a traceback for bad input.
"""

from __future__ import annotations


class EndostateInputError(ValueError):
    """Bad user input: the message is one line, ready to show to a person."""

    def __init__(self, where: str, what: str):
        self.where = str(where)
        self.what = str(what)
        super().__init__(f"{self.where}: {self.what}")
