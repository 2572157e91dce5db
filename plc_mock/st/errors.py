"""The ST executor's exception tree.

    StError
     +-- StCompileError          the source cannot be loaded (names the file:line)
     |    +-- UnsupportedConstruct   valid ST the executor does not implement
     +-- StRuntimeError          a cycle failed (array bound, division by zero, ...)
     +-- SymbolError             bad symbol path, size or value given to the memory API
"""

from __future__ import annotations

__all__ = ["StError", "StCompileError", "UnsupportedConstruct", "StRuntimeError", "SymbolError"]


class StError(Exception):
    """Base of every error raised by :mod:`plc_mock.st`."""


class StCompileError(StError):
    """The ST source cannot be loaded; the message starts with ``file:line:``."""


class UnsupportedConstruct(StCompileError):
    """A construct that parses but the executor does not implement (never skipped silently)."""

    def __init__(self, where: str, construct: str, detail: str = "") -> None:
        self.where = where
        self.construct = construct
        text = f"{where}: unsupported construct {construct}"
        super().__init__(f"{text}: {detail}" if detail else text)


class StRuntimeError(StError):
    """A task cycle failed inside ST code; the message starts with ``file:line:``."""


class SymbolError(StError, KeyError):
    """A symbol path that does not exist, or bytes/values that do not fit its type."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""
