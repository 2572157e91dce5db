"""The gateway's link to the PLC: sources that read torque samples, the sink that writes verdicts.

Data flows PLC -> source -> detector -> sinks. Modules:

- :mod:`gateway.plc.layout`: the wire contract (symbol names, byte layouts).
- :mod:`gateway.plc.stream`: what sources yield (SampleBatch with gap
  accounting, LinkDown/LinkUp) and the sequence tracker behind it.
- :mod:`gateway.plc.ads_link`: ADS via pyads (AdsLink, AdsSource, AdsSink).
- :mod:`gateway.plc.opcua_source`: the same batches from TF6100-style OPC-UA nodes.
- :mod:`gateway.plc.polling`: the Source protocol and the poll schedule.
- :mod:`gateway.plc.wiring`: one robot's source and sink from its config.
- :mod:`gateway.plc.errors`: the exception tree.

See docs/PLC_LINK.md.
"""

import typing as _typing

from gateway.plc.ads_link import AdsLink, AdsSink, AdsSource, Backoff
from gateway.plc.errors import (
    PlcLinkError,
    PlcNotRunning,
    PlcProtocolError,
    PlcUnreachable,
    WriteNotAllowed,
)
from gateway.plc.layout import GatewayStatusRecord
from gateway.plc.polling import PollSchedule, Source
from gateway.plc.stream import Gap, LinkDown, LinkUp, SampleBatch, SourceEvent
from gateway.plc.wiring import RobotLink, robot_link

__all__ = [
    "AdsLink",
    "AdsSink",
    "AdsSource",
    "Backoff",
    "Gap",
    "GatewayStatusRecord",
    "LinkDown",
    "LinkUp",
    "OpcUaSource",
    "PlcLinkError",
    "PlcNotRunning",
    "PlcProtocolError",
    "PlcUnreachable",
    "PollSchedule",
    "RobotLink",
    "SampleBatch",
    "Source",
    "SourceEvent",
    "WriteNotAllowed",
    "robot_link",
]


def __getattr__(name: str) -> object:
    # OpcUaSource loads asyncua: only a robot whose source is "opcua" needs it, so the
    # gateway process of ADS-only robots never imports it.
    if name == "OpcUaSource":
        from gateway.plc.opcua_source import OpcUaSource

        globals()[name] = OpcUaSource
        return OpcUaSource
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if _typing.TYPE_CHECKING:
    from gateway.plc.opcua_source import OpcUaSource
