"""The gateway's Prometheus metrics (one registry per process, label ``robot``).

Served over HTTP at ``[metrics] host:port`` (``/metrics``) by
:meth:`GatewayMetrics.serve`. Names (docs/RUNTIME.md explains each):

- ``cdpr_samples_processed_total``, ``cdpr_samples_lost_total``
- ``cdpr_sample_to_write_seconds``: age of the newest judged sample when its
  verdict was written to the PLC (every write after new samples);
- ``cdpr_verdict_change_latency_seconds``: age of the sample that changed the
  verdict when that change was written;
- ``cdpr_model_updates_total`` (calibrations and refits), ``cdpr_reconnects_total``,
  ``cdpr_link_outages_total``, ``cdpr_plc_write_failures_total``;
- ``cdpr_opcua_server_restarts_total``: the OPC-UA server process replaced
  after it died or hung (no label);
- gauges ``cdpr_safe_to_proceed``, ``cdpr_anomaly``, ``cdpr_detector_state``
  (E_DetectorState value), ``cdpr_relative_distance``, ``cdpr_stop_id``;
- ``cdpr_opcua_login_failures_total`` (wrong passwords, unknown users) and
  ``cdpr_opcua_login_lockouts_total`` (label ``key``: ``address`` or
  ``certificate``), from the OPC-UA server (docs/OPCUA.md).

A sample's age is estimated from its sequence number: the newest sample of a
poll is taken as read at the poll's return time, and every sample before it
is 10 ms (one PLC cycle) older per step of ``nSeq``. The newest sample is in
truth up to one cycle older than the read, so the estimate is low by at most
10 ms.
"""

from __future__ import annotations

import threading
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

__all__ = ["GatewayMetrics", "LATENCY_BUCKETS_S"]

LATENCY_BUCKETS_S = (0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5)


class GatewayMetrics:
    """Every metric of the gateway, in its own registry (so tests can make several)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        label = ["robot"]
        self.samples_processed = Counter(
            "cdpr_samples_processed", "Samples judged by a detector", label, registry=r)
        self.samples_lost = Counter(
            "cdpr_samples_lost", "Samples lost before the gateway could read them "
            "(ring overrun, torn read, PLC restart)", label, registry=r)
        self.sample_to_write = Histogram(
            "cdpr_sample_to_write_seconds", "Estimated age of the newest judged sample "
            "when its verdict was written to the PLC", label, buckets=LATENCY_BUCKETS_S,
            registry=r)
        self.verdict_change_latency = Histogram(
            "cdpr_verdict_change_latency_seconds", "Estimated age of the sample that changed "
            "the verdict when the change was written to the PLC", label,
            buckets=LATENCY_BUCKETS_S, registry=r)
        self.model_updates = Counter(
            "cdpr_model_updates", "Detector calibrations and installed refits", label, registry=r)
        self.reconnects = Counter(
            "cdpr_reconnects", "Reconnects of the PLC link after an outage", label, registry=r)
        self.link_outages = Counter(
            "cdpr_link_outages", "Times the PLC link went down", label, registry=r)
        self.write_failures = Counter(
            "cdpr_plc_write_failures", "ST_GatewayStatus writes that did not reach the PLC",
            label, registry=r)
        self.safe = Gauge("cdpr_safe_to_proceed", "1 when the last verdict was safe", label,
                          registry=r)
        self.anomaly = Gauge("cdpr_anomaly", "1 when the last verdict flagged an anomaly", label,
                             registry=r)
        self.state = Gauge("cdpr_detector_state", "E_DetectorState of the last verdict "
                           "(0 OFFLINE, 1 CALIBRATING, 2 MONITORING, 3 UPDATING, 4 FAULT)",
                           label, registry=r)
        self.relative_distance = Gauge(
            "cdpr_relative_distance", "Moving-average distance over the threshold (NaN: none)",
            label, registry=r)
        self.stop_id = Gauge("cdpr_stop_id", "Stop the platform rests at (0: none)", label,
                             registry=r)
        self.opcua_login_failures = Counter(
            "cdpr_opcua_login_failures", "OPC-UA logins refused for an unknown user or a "
            "wrong password", registry=r)
        self.opcua_login_lockouts = Counter(
            "cdpr_opcua_login_lockouts", "OPC-UA login lock-outs after repeated failures, "
            "per client address or certificate", ["key"], registry=r)
        self.opcua_restarts = Counter(
            "cdpr_opcua_server_restarts", "Times the OPC-UA server process died or hung and "
            "was started again", registry=r)
        self._server: WSGIServer | None = None
        self._thread: threading.Thread | None = None

    def serve(self, host: str, port: int) -> None:
        """Serve ``/metrics`` at ``host:port`` in a daemon thread (OSError if it cannot bind)."""
        self._server, self._thread = start_http_server(port, addr=host, registry=self.registry)

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
