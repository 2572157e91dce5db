"""The one exception and the one warning of ``gateway.recordings``.

::

    GatewayError, ValueError
     └── RecordingError      bad recording or label file (path, line, reason)
    UserWarning
     └── RecordingWarning    data dropped or ignored (truncated last line, bad cache entry)
"""

from __future__ import annotations

from pathlib import Path

from gateway.errors import GatewayError

__all__ = ["RecordingError", "RecordingWarning"]


class RecordingError(GatewayError, ValueError):
    """A recording or label file cannot be read.

    ``path`` is the file, ``line`` the 1-based line number (None when the
    problem is not on one line, e.g. a missing header), ``reason`` what is
    wrong, and ``text`` the offending line (None without a line). ``str()``
    of the error names all of them.
    """

    def __init__(
        self, path: str | Path, line: int | None, reason: str, text: str | None = None
    ) -> None:
        self.path = Path(path)
        self.line = line
        self.reason = reason
        self.text = text
        where = f"{self.path}" if line is None else f"{self.path}, line {line}"
        message = f"{where}: {reason}"
        if text is not None:
            shown = text if len(text) <= 200 else text[:200] + "..."
            message += f"\n    {shown!r}"
        super().__init__(message)

    def __reduce__(self):  # keep the attributes when pickled (e.g. across processes)
        return (type(self), (self.path, self.line, self.reason, self.text))


class RecordingWarning(UserWarning):
    """Something in a recording was dropped or ignored; the message says what."""
