"""Errors the library raises for bad input.

Library code raises these; only the CLI turns them into a one-line message and
exit status 2 (see ``posegraph_map.cli``).

Every error here crosses process boundaries intact: a front-end worker raises it, the
process pool pickles it back, and the parent re-raises the same message. An exception
whose ``__init__`` takes more than the message must say how to rebuild itself
(``__reduce__``), or unpickling fails with ``TypeError: __init__() missing ... argument``.
"""

from __future__ import annotations

from pathlib import Path


class PosegraphMapError(Exception):
    """Base class of every error this package raises on purpose."""


class InputError(PosegraphMapError):
    """Bad user input: names the file, the row or key, and the problem.

    ``str(err)`` is the one-line message the CLI prints, e.g.
    ``captures.csv: row 4 (id 3), column 'x': 'abc' is not a number``.
    """

    def __init__(self, path: str | Path | None, problem: str, where: str | None = None):
        self.path = None if path is None else Path(path)
        self.where = where
        self.problem = problem
        parts = []
        if self.path is not None:
            parts.append(str(self.path))
        if where:
            parts.append(where)
        head = ": ".join(parts)
        message = f"{head}: {problem}" if head else problem
        super().__init__(" ".join(message.split()))  # always one line

    def __reduce__(self):
        # rebuild from the constructor's own arguments (``args`` holds only the joined message)
        return (type(self), (self.path, self.problem, self.where))


class RotationError(ValueError):
    """A matrix that should be a proper rotation is not one."""
