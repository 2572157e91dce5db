"""The gateway's log format: ``key=value`` lines on stderr (docs/RUNTIME.md, "Logs").

Light on imports: the OPC-UA child process (:mod:`gateway.opcua.process`) logs
the same way as the gateway process without loading the detector.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["configure_logging"]


def configure_logging(level: str) -> None:
    """key=value log lines on stderr: ``time level logger event=... robot=...``."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(
        "%(asctime)s.%(msecs)03d level=%(levelname)s logger=%(name)s %(message)s",
        datefmt="%Y-%m-%dT%H:%M:%S"))
    handler.set_name("cdpr-gateway")
    root = logging.getLogger()
    # Replace only our own handler (configure twice = one handler), keep anyone else's.
    for old in [h for h in root.handlers if h.get_name() == "cdpr-gateway"]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    # asyncua logs every session and subscription at INFO; keep its warnings only.
    logging.getLogger("asyncua").setLevel(max(logging.WARNING, root.level))
