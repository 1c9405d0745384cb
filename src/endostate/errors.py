"""The one exception type for bad input.

Every check on user input (model files, logs, campaigns, posterior files)
raises :class:`EndostateInputError` with a single line that names the file, the
row or key, and what was expected. The command line prints that line and exits
with status 2; it never shows a traceback for bad input.
"""

from __future__ import annotations

import math
import numbers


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


def whole_number(value: object, where: str, low: int = 1, high: int | None = None,
                 expected: str | None = None) -> int:
    """``value`` as an int if it is a whole number from ``low`` to ``high`` (None: no upper
    bound), else :class:`EndostateInputError` at ``where``. A bool, a string, NaN or an
    infinity is not a whole number; 3.0 is. expected: the message's "expected ..." text
    (default "a whole number >= low", or "from low to high")."""
    ok = (isinstance(value, numbers.Real) and not isinstance(value, bool)
          and math.isfinite(value) and int(value) == value and value >= low
          and (high is None or value <= high))
    if not ok:
        if expected is None:
            expected = (f"a whole number >= {low}" if high is None
                        else f"a whole number from {low} to {high}")
        raise EndostateInputError(where, f"expected {expected}, got {value!r}")
    return int(value)
