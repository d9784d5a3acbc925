"""The one error type the CLI turns into a one-line message and exit code 2."""

from __future__ import annotations

import re
from pathlib import Path

MAX_SHOWN = 120  # characters of a path or name an error line shows
_MAX_WORD = 60  # characters of one name or value quoted inside a problem
_MAX_PROBLEM = 160
_LONG_WORD = re.compile(rf"\S{{{_MAX_WORD + 1},}}")


def shorten(text: str, limit: int = MAX_SHOWN) -> str:
    """`text` on one line (control characters escaped), cut in the middle with '…' past `limit`."""
    if not text.isprintable():
        text = "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)
    if len(text) <= limit:
        return text
    head = (limit - 1) // 2
    return f"{text[:head]}…{text[len(text) - (limit - 1 - head) :]}"


def short_problem(problem: str) -> str:
    """`problem` on one line, each long word (a name, a path) and the whole shortened."""
    words = _LONG_WORD.sub(lambda m: shorten(m[0], _MAX_WORD), problem)
    return shorten(words, _MAX_PROBLEM)


class InputError(Exception):
    """Bad user input: names the offending file and what is wrong with it.

    The message stays one short line whatever the input holds (a 5,000-character image name, a
    newline in a path); `path` keeps the full path.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = short_problem(problem)
        super().__init__(f"{shorten(self.path)}: {self.problem}")

    def __reduce__(self):
        """Pickle by (path, problem), so the error survives a worker process or a Ray task."""
        return (type(self), (self.path, self.problem))
