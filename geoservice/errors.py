"""The one exception type for bad input data."""

from __future__ import annotations

from pathlib import Path


class DataError(Exception):
    """Input data that cannot be used: a file and what is wrong with it.

    ``str(err)`` is a single line ``"<path>: <problem>"`` so that command-line tools and the HTTP
    service can report it as is.
    """

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = " ".join(str(problem).split())
        super().__init__(str(self))

    def __str__(self) -> str:
        return self.problem if self.path is None else f"{self.path}: {self.problem}"

    def __reduce__(self):  # keeps the two fields across process pools
        return (DataError, (self.path, self.problem))
