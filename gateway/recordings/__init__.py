"""Recording files and label logs of the paper authors' text format (INTERFACES.md section 1).

This package owns reading and writing those files and nothing else:

* ``write_recording`` / ``write_labels``: vectorised, atomic writers
  (``writer``).
* ``RecordingError`` / ``RecordingWarning``: the one exception and warning
  (``errors``).

See docs/RECORDINGS.md for the format, the exactness contract and the cache.
"""

from __future__ import annotations

from .errors import RecordingError, RecordingWarning
from .writer import write_labels, write_recording

__all__ = [
    "RecordingError",
    "RecordingWarning",
    "write_labels",
    "write_recording",
]
