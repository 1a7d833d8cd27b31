"""Errors raised for bad input.

Every error about an input names the input (a file path, or a parameter name) and says what is wrong
with it, so that a user sees ``scan.nii.gz: image is 4-D (256x256x20x3); pass volume=N to pick one``
instead of a traceback from deep inside NumPy.
"""

from __future__ import annotations

import os

__all__ = ["InputError", "MissingInputError", "one_line"]


class InputError(ValueError):
    """An input file or object cannot be used.

    Parameters
    ----------
    source : str or os.PathLike
        The file (or, for in-memory inputs, a short description such as ``"affine"``).
    problem : str
        What is wrong, in words a user can act on.
    """

    def __init__(self, source: str | os.PathLike, problem: str):
        self.source = os.fspath(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


class MissingInputError(InputError, FileNotFoundError):
    """An input file or folder does not exist."""

    def __init__(self, source: str | os.PathLike, problem: str = "no such file or folder"):
        super().__init__(source, problem)


def one_line(exc: BaseException, *, limit: int = 300) -> str:
    """An exception's message on one line (ITK's span several), at most ``limit`` characters:
    for a terminal's error line or a row of a batch summary."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."
