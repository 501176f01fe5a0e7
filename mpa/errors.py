"""Errors that name the file and field at fault."""

from __future__ import annotations


class MPAError(Exception):
    """Base class of every error this package raises on bad input."""


class FormatError(MPAError, ValueError):
    """A file on disk is missing, malformed or holds an out-of-range value.

    The message always starts with the file path and, when known, the field.
    """

    def __init__(self, path: object, field: str | None, problem: str):
        self.path = str(path)
        self.field = field
        self.problem = problem
        where = f"{self.path}: field '{field}'" if field else self.path
        super().__init__(f"{where}: {problem}")


class InputError(MPAError, ValueError):
    """A value passed in code (a plan, an action, a parameter) is invalid."""
