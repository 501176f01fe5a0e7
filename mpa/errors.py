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

    def __reduce__(self):  # cross process boundaries (pool, Ray) intact
        return (type(self), (self.path, self.field, self.problem))


class InputError(MPAError, ValueError):
    """A value passed in code (a plan, an action, a parameter) is invalid."""


class UnknownName(InputError, KeyError):
    """A name (agent, metric, study, ...) that no registry knows. Also a KeyError, for callers
    that look names up like keys."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""
