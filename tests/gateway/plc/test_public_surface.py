"""gateway.plc's public surface is what __all__ says, and robots build their links from config."""

from __future__ import annotations

import gateway.plc
from gateway.config import RobotConfig
from gateway.errors import GatewayError
from gateway.plc import AdsSource, OpcUaSource, robot_link


def test_exported_members_are_exactly_all():
    public = {name for name in dir(gateway.plc) if not name.startswith("_")}
    modules = {"ads_link", "errors", "layout", "opcua_source", "polling", "stream", "wiring"}
    assert public - modules == set(gateway.plc.__all__)
    for name in set(gateway.plc.__all__) - {"SourceEvent"}:  # a type alias (a union)
        assert getattr(gateway.plc, name).__module__.startswith("gateway.plc")


def test_exceptions_form_one_tree():
    for name in ("PlcUnreachable", "PlcNotRunning", "PlcProtocolError", "WriteNotAllowed"):
        assert issubclass(getattr(gateway.plc, name), gateway.plc.PlcLinkError)
    assert issubclass(gateway.plc.PlcLinkError, GatewayError)


def test_robot_link_follows_the_config():
    ads = robot_link(RobotConfig(name="r1", ip="127.0.0.61", poll_interval_s=0.02))
    assert isinstance(ads.source, AdsSource) and ads.source.link is ads.ads is ads.sink.link
    assert ads.source.poll_interval_s == 0.02
    address = (ads.ads.ams_net_id, ads.ads.ip, ads.ads.ams_port)
    assert address == ("127.0.0.61.1.1", "127.0.0.61", 851)
    ua = robot_link(RobotConfig(source="opcua", opcua_endpoint="opc.tcp://127.0.0.62:4840"))
    assert isinstance(ua.source, OpcUaSource) and ua.source.endpoint == "opc.tcp://127.0.0.62:4840"
    assert ua.sink.link is ua.ads
