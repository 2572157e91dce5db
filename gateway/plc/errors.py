"""The PLC link's exceptions, onto which pyads, asyncua and OS errors are mapped.

::

    PlcLinkError                 anything that went wrong talking to the PLC
    ├── PlcUnreachable           no answer: timeout, refused or reset connection,
    │                            missing route, ADS port not open, server gone
    ├── PlcNotRunning            the PLC answers but its ADS state is not RUN
    │                            (STOP, CONFIG, restarting)
    ├── PlcProtocolError         the PLC answered, but not as the contract says:
    │                            unknown symbol, wrong size, ADS device error,
    │                            changed symbol table (online change)
    └── WriteNotAllowed          the gateway tried to write a symbol outside its
                                 whitelist; raised before anything is sent

Every error of a source or sink is one of these; the original backend error
is chained as ``__cause__``. After any of them but ``WriteNotAllowed`` the
link is closed and must reconnect (handles and symbol info may be stale).
"""

from __future__ import annotations

import pyads

from gateway.errors import GatewayError

__all__ = [
    "PlcLinkError",
    "PlcNotRunning",
    "PlcProtocolError",
    "PlcUnreachable",
    "WriteNotAllowed",
    "from_ads_error",
]


class PlcLinkError(GatewayError):
    """Base of every error raised by ``gateway.plc``."""


class PlcUnreachable(PlcLinkError):
    """The PLC did not answer (timeout, connection lost, no route)."""


class PlcNotRunning(PlcLinkError):
    """The PLC answered, but its ADS state is not RUN."""


class PlcProtocolError(PlcLinkError):
    """The PLC answered, but not as docs/INTERFACES.md section 3 says it must."""


class WriteNotAllowed(PlcLinkError):
    """A write to a symbol outside the whitelist was refused before sending."""


# ADS device errors (0x700..0x744) mean the PLC received the request and
# refused it. Everything else pyads reports (AdsLib's negative errno-style
# codes, 0x745 timeout, 0x746+ client-side port/router errors, 1..0x6FF
# router errors such as 6 "target port not found", 7 "missing route") means
# the request did not get an answer from the PLC program.
_DEVICE_ERRORS = range(0x700, 0x745)


def from_ads_error(error: pyads.ADSError | OSError, doing: str) -> PlcLinkError:
    """Map a pyads or OS error raised while ``doing`` onto the tree above."""
    code = getattr(error, "err_code", None)
    if isinstance(error, pyads.ADSError) and code in _DEVICE_ERRORS:
        return PlcProtocolError(f"{doing}: PLC refused the request: {error}")
    return PlcUnreachable(f"{doing}: no answer from the PLC: {error}")
