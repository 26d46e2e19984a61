"""The package's user-facing error type (kept apart so that every module can raise it without
importing the modules that hold shapes)."""
from __future__ import annotations

__all__ = ["ShapeError"]


class ShapeError(ValueError):
    """A shape file or array that cannot be used; the message names the file and the problem."""
