"""Recording files and label logs of the paper authors' text format (docs/INTERFACES.md section 1).

This package owns reading and writing those files and nothing else:

* ``read_recording`` -> ``Recording``: vectorised reader with a binary cache
  keyed by the file's content (``reader``, ``_fast``, ``_lines``, ``cache``).
* ``read_labels``: the true anomaly intervals of a label log (``labels``).
* ``write_recording`` / ``write_labels``: vectorised, atomic writers
  (``writer``).
* ``RecordingError`` / ``RecordingWarning``: the one exception and warning
  (``errors``).

See docs/RECORDINGS.md for the format, the exactness contract and the cache.
"""

from __future__ import annotations

from .errors import RecordingError, RecordingWarning
from .labels import read_labels
from .reader import Recording, read_recording
from .writer import write_labels, write_recording

__all__ = [
    "Recording",
    "RecordingError",
    "RecordingWarning",
    "read_labels",
    "read_recording",
    "write_labels",
    "write_recording",
]
