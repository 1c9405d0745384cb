"""The one exception type for bad input.

Every check on user input (model files, logs, campaigns, posterior files)
raises :class:`EndostateInputError` with a single line that names the file, the
row or key, and what was expected. The command line prints that line and exits
with status 2; it never shows a traceback for bad input.
"""

from __future__ import annotations


def one_line(text: object) -> str:
    """``text`` with line breaks and other unprintable characters escaped (\\n, \\x1b):
    file content quoted in a message can neither break it nor reach the terminal."""
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in str(text))


class EndostateInputError(ValueError):
    """Bad user input: the message is one line, ready to show to a person."""

    def __init__(self, where: str, what: str):
        self.where = one_line(where)
        self.what = one_line(what)
        super().__init__(f"{self.where}: {self.what}")
