"""Saved models never make a restarted gateway blind, and a Recalibrate in a gust does not.

``cdpr-gateway run`` and ``cdpr-plc-mock serve`` (the ST program replaying simulated
recordings at 3x) in subprocesses; an independent pyads client (tools.plc_watcher
PlcWatcher) records every verdict that reaches ``GVL_CDPR.stGateway``, with the PLC's own
sample count as the clock, so each verdict can be placed inside or outside a gust.

1. Three gateway runs on one model folder. The first replays calm, then a gust; the second
   and third start while the wind blows (the gateway comes up in a gust: its loaded model
   is checked on gust data), then calm, then a second gust. Every run must flag its late
   gust and never report safe inside any gust. (A gateway that recalibrates as soon as a
   loaded model fails its check learns the wind and saves that model; the run after it
   trusts the saved model and reads the next gust as safe.)
2. An operator calls Recalibrate over OPC-UA (secure endpoint, operator login) 3 s into a
   gust: the call says "deferred", the stop recalibrates only once calm, and the next gust
   is flagged and never read as safe.
"""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto import cert_gen
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID

from gateway.opcua.passwords import hash_password
from gateway.recordings import write_labels, write_recording
from plc_mock.process import start_mock
from plc_mock.simulator import FanInterval, simulate_schedule
from tools.gateway_process import GatewayProcess
from tools.plc_watcher import PlcView, PlcWatcher

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SPEED = 3
RATE = 100.0
# The fan spins up over its first second, so a gust is due to be flagged within 2 s of
# switch-on (as in the other loop tests); from then to switch-off no verdict may be safe.
FLAG_WITHIN_S = 2.0
# The watcher reads the PLC every 20 ms (6 PLC samples at 3x): the gusts and the windows
# checked last seconds, and a finer poll costs the mock and this process CPU they share.
WATCH_PERIOD_S = 0.02


def write_gust_recording(folder: Path, name: str, gusts: list[FanInterval], duration_s: float,
                         seed: int) -> Path:
    rec = simulate_schedule(gusts, duration_s, calibration_s=10.0, seed=seed)
    path = folder / f"{name}.csv"
    write_recording(path, rec.time_s, rec.torque_nm, rec.calibration_s,
                    duration_s=rec.duration_s)
    write_labels(path.with_suffix(".log"), rec.labels)
    return path


def plc_s(view: PlcView) -> float:
    return view.sample_count / RATE


def timeline(views: list[PlcView]) -> str:
    lines, last = [], None
    for v in views:
        key = (v.state, v.safe, v.anomaly)
        if key != last:
            lines.append(f"{plc_s(v):7.2f} s state={v.state} safe={v.safe:d} anomaly={v.anomaly:d}")
            last = key
    return "\n".join(lines)


def replay(recording: Path, ip: str, gateway: GatewayProcess) -> list[PlcView]:
    """Serve ``recording`` once to the running ``gateway``; every verdict the PLC held."""
    gateway.wait_for_line("event=robot_start", timeout_s=60)
    with start_mock(["--recording", str(recording), "--speed", str(SPEED), "--ip", ip,
                     "--linger", "1"], timeout_s=120) as mock:
        with PlcWatcher(mock.ams_net_id, mock.ip, WATCH_PERIOD_S) as watcher:
            mock.process.wait()
        return list(watcher.views)


def check_gusts(views: list[PlcView], gusts: list[FanInterval], must_flag: list[FanInterval],
                what: str) -> None:
    seen = f"{what}:\n{timeline(views)}"
    for gust in gusts:
        inside = [v for v in views if gust.start_s + FLAG_WITHIN_S <= plc_s(v) <= gust.end_s]
        assert inside, f"no verdict read inside the gust {gust}; {seen}"
        assert not any(v.safe for v in inside), f"safe inside the gust {gust}; {seen}"
    for gust in must_flag:
        assert any(v.anomaly for v in views if gust.start_s <= plc_s(v) <= gust.end_s), \
            f"the gust {gust} was never flagged; {seen}"


# ------------------------------------------------------------------------------ restarts

FIRST_RUN_GUST = FanInterval(22.0, 35.0, 2)
# The early gust outlasts the gateway's start, its history refill and the loaded model's
# check (~20 s): the check fails in the wind. The late one comes after the 30-s guard.
EARLY_GUST, LATE_GUST = FanInterval(0.5, 32.0, 2), FanInterval(92.0, 112.0, 2)


def test_a_gateway_restarted_on_its_own_saved_models_flags_every_gust(
        tmp_path, gateway_config, start_gateway, addresses):
    next_address, free_port = addresses
    models = tmp_path / "models"
    runs = [("first", [FIRST_RUN_GUST], 40.0, 71),
            ("second", [EARLY_GUST, LATE_GUST], 115.0, 72),
            ("third", [EARLY_GUST, LATE_GUST], 115.0, 73)]
    for name, gusts, duration_s, seed in runs:
        folder = tmp_path / name
        folder.mkdir()
        recording = write_gust_recording(folder, name, gusts, duration_s, seed)
        ip = next_address()
        config = gateway_config(folder, ip, models=models, opcua_port=free_port(ip),
                                metrics_port=free_port(ip))
        gateway = start_gateway("--config", str(config), "--speed", str(SPEED))
        views = replay(recording, ip, gateway)
        assert gateway.terminate() == 0
        log = "\n".join(line for line in gateway.lines if "event=verdict" not in line)
        if name == "first":
            assert (models / "cdpr1" / "stop-1.npz").is_file(), log
        else:
            assert re.search(r"event=robot_start .* models_loaded=\[1\]", log), log
        check_gusts(views, gusts, [g for g in gusts if g.start_s > 20.0],
                    f"{name} run\n{log[-3000:]}")


# ------------------------------------------------------------------------------ Recalibrate

OPERATOR, PASSWORD = "shift-lead", "op-secret"
# Between the gusts the stop must be calm long enough for the deferred Recalibrate to
# fit (10 s of calm by every test, after the platform's sway) and for its new model to
# pass its check, and for a second attempt if the first model flags on its first seconds
# (the pipeline allows three): 125 s of PLC time.
CALL_GUST, NEXT_GUST = FanInterval(20.0, 45.0, 2), FanInterval(170.0, 195.0, 2)


def make_client_certificate(folder: Path) -> tuple[str, Path, Path]:
    uri = "urn:cdpr-gateway-tests:operator-hmi"
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key, "operator-hmi", {}, [x509.UniformResourceIdentifier(uri), x509.DNSName("localhost")],
        extended=[ExtendedKeyUsageOID.CLIENT_AUTH])
    cert_path, key_path = folder / "hmi.der", folder / "hmi.pem"
    cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
    return uri, cert_path, key_path


def secure_config(folder: Path, ip: str, opcua_port: int, metrics_port: int,
                  client_cert: Path) -> Path:
    trusted = folder / "pki" / "trusted"
    trusted.mkdir(parents=True)
    (trusted / client_cert.name).write_bytes(client_cert.read_bytes())
    path = folder / "gateway.toml"
    path.write_text(f"""
[opcua]
endpoint = "opc.tcp://{ip}:{opcua_port}/cdpr-gateway"
certificate = "{folder / 'pki' / 'server_cert.der'}"
private_key = "{folder / 'pki' / 'server_key.pem'}"
trusted_dir = "{trusted}"

[[opcua.users]]
name = "{OPERATOR}"
role = "operator"
password_hash = "{hash_password(PASSWORD)}"

[detector]
calibration_s = 10.0

[[robots]]
name = "cdpr1"
ip = "{ip}"

[metrics]
host = "{ip}"
port = {metrics_port}

[models]
directory = "{folder / 'models'}"
""", encoding="utf-8")
    return path


async def call_recalibrate(endpoint: str, uri: str, cert: Path, key: Path) -> str:
    client = Client(endpoint, timeout=10)
    client.application_uri = uri
    await client.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key),
                              mode=ua.MessageSecurityMode.SignAndEncrypt)
    client.set_user(OPERATOR)
    client.set_password(PASSWORD)
    async with client:
        idx = await client.get_namespace_index("urn:cdpr-gateway")
        detector = client.get_node(ua.NodeId("CDPR.cdpr1.Detector", idx))
        return await detector.call_method(ua.QualifiedName("Recalibrate", idx))


@pytest.mark.timeout(180)
def test_a_recalibrate_sent_in_a_gust_never_leads_to_a_gust_read_as_safe(
        tmp_path, start_gateway, addresses):
    next_address, free_port = addresses
    recording = write_gust_recording(tmp_path, "gusts", [CALL_GUST, NEXT_GUST], 200.0, 81)
    ip = next_address()
    opcua_port = free_port(ip)
    uri, cert, key = make_client_certificate(tmp_path)
    config = secure_config(tmp_path, ip, opcua_port, free_port(ip), cert)
    gateway = start_gateway("--config", str(config), "--speed", str(SPEED))
    gateway.wait_for_line("event=robot_start", timeout_s=60)
    endpoint = f"opc.tcp://{ip}:{opcua_port}/cdpr-gateway"
    with start_mock(["--recording", str(recording), "--speed", str(SPEED), "--ip", ip,
                     "--linger", "1"], timeout_s=120) as mock:
        with PlcWatcher(mock.ams_net_id, mock.ip, WATCH_PERIOD_S) as watcher:
            calibrated = watcher.wait_for(lambda v: v.state == 2, 60, "monitoring")
            assert plc_s(calibrated) < CALL_GUST.start_s, "monitoring began too late"
            watcher.wait_for(lambda v: plc_s(v) >= CALL_GUST.start_s + 3.0, 60,
                             "3 s into the gust")
            result = asyncio.run(call_recalibrate(endpoint, uri, cert, key))
            mock.process.wait()
        views = list(watcher.views)
    assert gateway.terminate() == 0
    log = "\n".join(line for line in gateway.lines if "event=verdict" not in line)
    check_gusts(views, [CALL_GUST, NEXT_GUST], [NEXT_GUST], f"Recalibrate run\n{log[-3000:]}")
    assert result.startswith("deferred:"), result
    assert f"user={OPERATOR}" in log
    # it did recalibrate, on data after the gust, and the new model passed its check
    assert "event=recalibration_fit robot=cdpr1 stop=1 user=shift-lead" in log, log
    assert "event=recalibrated robot=cdpr1 stop=1" in log, log
