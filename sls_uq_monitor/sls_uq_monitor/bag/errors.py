"""The errors of the bag modules: each names the file concerned and what is wrong with it."""
from __future__ import annotations

from pathlib import Path


class BagError(Exception):
    """A bag cannot be used as asked. ``path`` is the file concerned, ``problem`` what is wrong."""

    def __init__(self, path, problem: str, hint: str = ""):
        self.path = Path(path)
        self.problem = problem
        self.hint = hint
        super().__init__(f"{self.path}: {problem}" + (f" ({hint})" if hint else ""))


class BagDamagedError(BagError):
    """The bag is damaged (incomplete or corrupt); what precedes the damage is readable."""


class BagSpaceError(BagError):
    """No space left on device while recording; the bag was closed with what was written."""

