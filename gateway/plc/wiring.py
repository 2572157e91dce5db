"""One robot's PLC link as the runtime uses it: its source and its sink, from its config.

The sink always writes over ADS (docs/INTERFACES.md: one ADS write of
ST_GatewayStatus); the source reads over ADS or OPC-UA as ``robot.source``
says. With ``source = "ads"`` both share one :class:`~gateway.plc.ads_link.AdsLink`
(one connection, one lock, one reconnect backoff).
"""

from __future__ import annotations

from dataclasses import dataclass

from gateway.config import RobotConfig
from gateway.plc.ads_link import AdsLink, AdsSink, AdsSource
from gateway.plc.polling import Source

__all__ = ["RobotLink", "robot_link"]


@dataclass(frozen=True)
class RobotLink:
    """``source.poll()`` feeds the detector; ``sink.write(...)`` answers the PLC."""

    name: str
    source: Source
    sink: AdsSink
    ads: AdsLink

    def close(self) -> None:
        """Close the source and the ADS link (write the final verdict first)."""
        self.source.close()
        self.ads.close()


def robot_link(robot: RobotConfig) -> RobotLink:
    """The source and sink of ``robot`` (nothing is connected until first used)."""
    assert robot.ams_net_id is not None  # RobotConfig fills it in (ip.1.1)
    ads = AdsLink(robot.ams_net_id, robot.ip, robot.ams_port)
    if robot.source == "opcua":
        from gateway.plc.opcua_source import OpcUaSource

        assert robot.opcua_endpoint is not None  # RobotConfig requires it for source opcua
        source: Source = OpcUaSource(robot.opcua_endpoint, robot.poll_interval_s)
    else:
        source = AdsSource(ads, robot.poll_interval_s)
    return RobotLink(robot.name, source, AdsSink(ads), ads)
