"""Exception classes of UberBake: every input problem a user can cause has one.

The CLI maps these to one-line messages and exit codes in one place
(`uberbake.cli`); the library never prints. Each error names the file and the
prim it is about, so a technical artist can go straight to the problem.
"""
from __future__ import annotations


class UberBakeError(Exception):
    """Base class. ``file`` and ``prim`` are optional context shown in messages."""

    def __init__(self, message: str, *, file: str | None = None, prim: str | None = None):
        self.file = file
        self.prim = prim
        self.detail = message
        super().__init__(self.format())

    def format(self) -> str:
        where = []
        if self.file:
            where.append(str(self.file))
        if self.prim:
            where.append(f"<{self.prim}>")
        return (": ".join(where) + ": " if where else "") + self.detail


class StageOpenError(UberBakeError):
    """The stage file is missing, unreadable or malformed."""


class CompositionError(UberBakeError):
    """A reference or payload could not be resolved (an error only with --strict)."""


class GeometryError(UberBakeError):
    """A mesh's data is invalid (non-finite points, counts that do not match indices...)."""


class LightError(UberBakeError):
    """A light's parameters are invalid (negative or non-finite intensity...)."""


class SchemaValueError(UberBakeError):
    """An UberBake schema attribute is out of its documented range."""


class BakeInputError(UberBakeError):
    """The stage cannot be baked as asked (no lights, no receivers, budget too large...)."""


class OutputError(UberBakeError):
    """The output cannot be written (unwritable folder, output equals an input layer...)."""


class RuntimeContextError(UberBakeError):
    """No OpenGL 4.3 compute context is available for the GLSL runtime."""
