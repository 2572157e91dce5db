"""node-opcua, an independent OPC-UA stack, against real gateway processes on both configs.

Two ``cdpr-gateway run`` processes for the module: one from
``config/gateway.toml`` (secure endpoints only, users appended) and one from
``config/demo.toml`` (SecurityPolicy None, anonymous, read-only). Each is moved
to a loopback address of these tests (127.0.0.185..194) and points its robot
at an address where no PLC answers, so the verdict stays OFFLINE and not safe
while the OPC-UA server is fully up. The client is ``tests/node/opcua_gateway_client.js``
(node-opcua-client, pinned by tests/node/package-lock.json); it follows
docs/OPCUA.md, and each test checks what that document promises: browse, read,
subscribe, the refusals, certificate trust both ways, roles, and the limits.
"""

from __future__ import annotations

import re
import shutil
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding

from gateway.config import load_config
from gateway.opcua.server import VARIABLES
from tools import addresses, node_clients
from tools.addresses import free_port
from tools.gateway_process import GatewayProcess
from tools.opcua_pki import (
    OPERATOR_PASSWORD,
    VIEWER_PASSWORD,
    ClientIdentity,
    make_client_identity,
    production_config_file,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

REPO = Path(__file__).resolve().parents[2]
_ADDRESSES = addresses.cycle(185, 194)
START_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Gateway:
    process: GatewayProcess
    endpoint: str
    config: Path
    server_certificate: Path | None
    metrics_url: str


def _pem_copy(identity: ClientIdentity) -> Path:
    pem = identity.certificate.with_suffix(".crt.pem")
    der = x509.load_der_x509_certificate(identity.certificate.read_bytes())
    pem.write_bytes(der.public_bytes(Encoding.PEM))
    return pem


def _move(text: str, ip: str, *, unreachable_plc: str) -> tuple[str, int]:
    """The metrics endpoint onto ``ip`` and the robot's PLC to where nothing answers."""
    port = free_port(ip)
    text = re.sub(r'(?m)^host = "127\.0\.0\.1".*$', f'host = "{ip}"', text)
    text = re.sub(r"(?m)^port = 9851$", f"port = {port}", text)
    text = re.sub(r'(?m)^ip = ".*"', f'ip = "{unreachable_plc}"', text)
    text = re.sub(r'(?m)^ams_net_id = ".*"', f'ams_net_id = "{unreachable_plc}.1.1"', text)
    return text, port


@pytest.fixture(scope="module")
def clients(tmp_path_factory: pytest.TempPathFactory) -> dict[str, ClientIdentity]:
    node_clients.require()
    folder = tmp_path_factory.mktemp("node-clients")
    made = {name: make_client_identity(folder, name) for name in ("node-hmi", "node-stranger")}
    return {name: ClientIdentity(i.application_uri, _pem_copy(i), i.private_key)
            for name, i in made.items()} | {f"{n}.der": i for n, i in made.items()}


@pytest.fixture(scope="module")
def production(tmp_path_factory: pytest.TempPathFactory, clients) -> Gateway:
    ip, plc = next(_ADDRESSES), next(_ADDRESSES)
    port = free_port(ip)
    folder = tmp_path_factory.mktemp("node-production")
    (folder / "pki" / "trusted").mkdir(parents=True)
    trusted = clients["node-hmi.der"]
    shutil.copy(trusted.certificate, folder / "pki" / "trusted" / "node-hmi.der")
    path = production_config_file(folder, ip, port)
    text, metrics_port = _move(path.read_text(), ip, unreachable_plc=plc)
    text = text.replace("certificate_hosts = []", f'certificate_hosts = ["{ip}", "hmi-gw.test"]')
    path.write_text(text)
    path.chmod(0o640)
    config = load_config(path)
    with GatewayProcess("--config", str(path)) as process:
        process.wait_for_line("event=opcua_serving", START_TIMEOUT_S)
        yield Gateway(process, config.opcua.endpoint, path, config.opcua.certificate,
                      f"http://{ip}:{metrics_port}/metrics")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Gateway:
    ip, plc = next(_ADDRESSES), next(_ADDRESSES)
    port = free_port(ip)
    folder = tmp_path_factory.mktemp("node-demo")
    text = (REPO / "config" / "demo.toml").read_text()
    endpoint = f"opc.tcp://{ip}:{port}/cdpr-gateway"
    text = text.replace('endpoint = "opc.tcp://127.0.0.1:4840/cdpr-gateway"',
                        f'endpoint = "{endpoint}"')
    text = text.replace('directory = "../build/demo-models"', 'directory = "models"')
    text, metrics_port = _move(text, ip, unreachable_plc=plc)
    path = folder / "demo.toml"
    path.write_text(text)
    with GatewayProcess("--config", str(path)) as process:
        process.wait_for_line("event=opcua_serving", START_TIMEOUT_S)
        yield Gateway(process, endpoint, path, None, f"http://{ip}:{metrics_port}/metrics")


def run_client(gateway: Gateway, tmp_path: Path, *, identity: ClientIdentity | None = None,
               policy: str = "None", mode: str = "None", trust_server: bool = True,
               user: str | None = None, password: str | None = None,
               steps: list[dict] | None = None, server_certificate: Path | None = None) -> dict:
    args = {"endpoint": gateway.endpoint, "policy": policy, "mode": mode,
            "pki": str(tmp_path / "node-pki"), "user": user, "password": password,
            "steps": steps or []}
    if identity is not None:
        args |= {"certificate": str(identity.certificate),
                 "privateKey": str(identity.private_key),
                 "applicationUri": identity.application_uri}
    if trust_server and gateway.server_certificate is not None:
        args["trustServer"] = str(gateway.server_certificate)
    if server_certificate is not None:
        args["serverCertificate"] = str(server_certificate)
    return node_clients.run("opcua_gateway_client.js", args, timeout=90)


def secure(gateway: Gateway, tmp_path: Path, clients, user: str, password: str,
           steps: list[dict], **kwargs) -> dict:
    return run_client(gateway, tmp_path, identity=clients["node-hmi"], policy="Basic256Sha256",
                      mode="SignAndEncrypt", user=user, password=password, steps=steps, **kwargs)


def by_op(result: dict) -> dict[str, dict]:
    assert result["connected"], result
    return {step["op"]: step for step in result["steps"]}


READ = {"op": "read", "names": ["State", "SafeToProceed", "Anomaly", "StopId", "MotorContribution"]}
SUBSCRIBE_1MS = {"op": "subscribe", "interval_ms": 1}


# --------------------------------------------------------------------------- production config


def test_viewer_browses_reads_and_subscribes_with_a_revised_interval(production, clients,
                                                                     tmp_path) -> None:
    steps = by_op(secure(production, tmp_path, clients, "hmi", VIEWER_PASSWORD,
                         [{"op": "browse"}, READ, SUBSCRIBE_1MS, {"op": "limits"}]))
    assert steps["browse"]["names"] == sorted([*VARIABLES, "Recalibrate"])
    # No PLC answers: the verdict is the documented start state, not safe.
    values = steps["read"]["values"]
    assert {name: values[name] for name in ("State", "SafeToProceed", "Anomaly", "StopId")} == {
        "State": "OFFLINE", "SafeToProceed": False, "Anomaly": False, "StopId": 0}
    assert len(values["MotorContribution"]) == 4  # Float[4]
    config = load_config(production.config).opcua
    subscribed = steps["subscribe"]
    assert subscribed["ok"], subscribed
    assert subscribed["first_value"] == "OFFLINE"
    assert subscribed["revised_publishing_interval_ms"] == config.min_publishing_interval_ms
    assert steps["limits"]["limits"] == dict.fromkeys(
        ["MaxNodesPerRead", "MaxNodesPerBrowse", "MaxMonitoredItemsPerCall"],
        config.max_nodes_per_request)


def test_a_read_beyond_the_advertised_limit_gets_bad_too_many_operations(production, clients,
                                                                          tmp_path) -> None:
    limit = load_config(production.config).opcua.max_nodes_per_request
    result = secure(production, tmp_path, clients, "hmi", VIEWER_PASSWORD,
                    [{"op": "bigread", "count": limit}, {"op": "bigread", "count": limit + 1},
                     {"op": "bigread", "count": 50_000}])
    at_limit, over, far_over = result["steps"]
    assert at_limit["ok"] and at_limit["results"] == limit
    assert (over["ok"], over["status"]) == (False, "BadTooManyOperations")
    assert (far_over["ok"], far_over["status"]) == (False, "BadTooManyOperations")


def test_roles_as_the_server_reports_and_enforces_them(production, clients, tmp_path) -> None:
    viewer = by_op(secure(production, tmp_path, clients, "hmi", VIEWER_PASSWORD,
                          [{"op": "attributes"}, {"op": "call"}, {"op": "write"}]))
    assert viewer["attributes"]["user_executable"] is False
    assert viewer["attributes"]["user_access_level"] == 1  # CurrentRead
    assert (viewer["call"]["ok"], viewer["call"]["status"]) == (False, "BadUserAccessDenied")
    assert (viewer["write"]["ok"], viewer["write"]["status"]) == (False, "BadUserAccessDenied")

    operator = by_op(secure(production, tmp_path, clients, "shift-lead", OPERATOR_PASSWORD,
                            [{"op": "attributes"}, {"op": "call"}, {"op": "write"}]))
    assert operator["attributes"]["user_executable"] is True
    assert operator["attributes"]["user_access_level"] == 1
    # The call reaches the runtime, which has nothing to recalibrate yet.
    assert operator["call"]["status"] == "BadInvalidState"
    assert operator["call"]["output"] == ["refused: no stop visited yet: nothing to recalibrate"]
    assert (operator["write"]["ok"], operator["write"]["status"]) == (False,
                                                                      "BadUserAccessDenied")
    production.process.wait_for_line(r"Recalibrate of cdpr1 by user shift-lead refused", 10)


def test_an_untrusted_client_certificate_is_refused(production, clients, tmp_path) -> None:
    result = run_client(production, tmp_path, identity=clients["node-stranger"],
                        policy="Basic256Sha256", mode="SignAndEncrypt", user="hmi",
                        password=VIEWER_PASSWORD)
    assert not result["connected"]
    assert result["error"] == "BadCertificateUntrusted", result


def test_the_client_refuses_a_server_it_does_not_trust(production, clients, tmp_path) -> None:
    result = secure(production, tmp_path, clients, "hmi", VIEWER_PASSWORD, [],
                    trust_server=False)
    assert not result["connected"]
    assert "certificate" in result["error_text"].lower() or "Bad" in result["error"], result


def test_the_server_certificate_names_the_configured_hosts(production) -> None:
    cert = x509.load_der_x509_certificate(production.server_certificate.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    ip = production.endpoint.split("//")[1].split(":")[0]
    assert "hmi-gw.test" in san.get_values_for_type(x509.DNSName)
    assert ip in {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    assert "urn:cdpr-gateway:server" in san.get_values_for_type(x509.UniformResourceIdentifier)


def test_a_stock_client_finds_no_forbidden_endpoint(production, clients, tmp_path) -> None:
    result = run_client(production, tmp_path, identity=clients["node-hmi"],
                        policy="Basic128Rsa15", mode="SignAndEncrypt", user="hmi",
                        password=VIEWER_PASSWORD)
    assert not result["connected"]
    assert "Cannot find an Endpoint" in result["error_text"], result


@pytest.mark.parametrize("policy,mode,status,reason", [
    ("Basic128Rsa15", "SignAndEncrypt", "BadSecurityPolicyRejected",
     "security policy 'Basic128Rsa15' is not offered"),
    ("Basic256", "SignAndEncrypt", "BadSecurityPolicyRejected",
     "security policy 'Basic256' is not offered"),
    ("Basic256Sha256", "Sign", "BadSecurityModeRejected",
     "security mode Sign is not offered with Basic256Sha256"),
    ("Aes256_Sha256_RsaPss", "Sign", "BadSecurityModeRejected",
     "security mode Sign is not offered with Aes256_Sha256_RsaPss"),
])
def test_forbidden_policies_are_refused_by_the_server_with_a_status_code(
        production, clients, tmp_path, policy, mode, status, reason) -> None:
    """The client skips discovery (it is given the server certificate), as an attacker's
    would: the server answers with an ERR message (status and reason) and closes, and
    logs one line. node-opcua logs the ERR's reason but reports only the closed socket
    (tests/security/test_opcua_lockdown.py checks the status code with asyncua)."""
    mark = len(production.process.lines)
    result = run_client(production, tmp_path, identity=clients["node-hmi"], policy=policy,
                        mode=mode, user="hmi", password=VIEWER_PASSWORD, steps=[READ],
                        server_certificate=production.server_certificate)
    print(f"\n{policy}/{mode}: refused after {result['connect_s']:.2f} s: "
          f"{result['error_text']}")
    assert not result["connected"]
    assert any(reason in line for line in result["log"]), result["log"]
    production.process.wait_for_line(r"secure channel from \S+ refused", 10, after=mark)
    refusals = production.process.lines_matching(r"secure channel from \S+ refused", mark)
    assert len(refusals) == 1, refusals
    assert status in refusals[0]
    assert not production.process.lines_matching("Traceback", mark)


def test_a_wrong_password_is_refused_and_counted(production, clients, tmp_path) -> None:
    # Last in the module: the failure makes logins from this address back off.
    result = secure(production, tmp_path, clients, "hmi", "not-the-password", [READ])
    assert not result["connected"]
    assert result["error"] == "BadUserAccessDenied", result
    metrics = urllib.request.urlopen(production.metrics_url, timeout=10).read().decode()
    assert re.search(r"(?m)^cdpr_opcua_login_failures_total 1\.0$", metrics), metrics[-2000:]


# --------------------------------------------------------------------------- demo config


def test_demo_anonymous_reads_browses_and_subscribes_but_changes_nothing(demo,
                                                                          tmp_path) -> None:
    steps = by_op(run_client(demo, tmp_path, steps=[
        {"op": "browse"}, READ, SUBSCRIBE_1MS, {"op": "attributes"}, {"op": "call"},
        {"op": "write"}, {"op": "bigread", "count": 50_000}]))
    assert steps["browse"]["names"] == sorted([*VARIABLES, "Recalibrate"])
    assert steps["read"]["values"]["State"] == "OFFLINE"
    assert steps["subscribe"]["revised_publishing_interval_ms"] == 50.0
    assert steps["attributes"]["user_executable"] is False
    assert steps["attributes"]["user_access_level"] == 1
    assert (steps["call"]["ok"], steps["call"]["status"]) == (False, "BadUserAccessDenied")
    assert (steps["write"]["ok"], steps["write"]["status"]) == (False, "BadUserAccessDenied")
    assert steps["bigread"]["status"] == "BadTooManyOperations"


def test_demo_refuses_secure_policies_it_does_not_offer(demo, clients, tmp_path) -> None:
    # The demo has no certificate; any will do, the policy is refused before decryption.
    result = run_client(demo, tmp_path, identity=clients["node-hmi"], policy="Basic256Sha256",
                        mode="SignAndEncrypt", trust_server=False,
                        server_certificate=clients["node-stranger.der"].certificate)
    assert not result["connected"]
    assert any("security policy 'Basic256Sha256' is not offered" in line
               for line in result["log"]), result["log"]
    demo.process.wait_for_line(r"secure channel from \S+ refused: .*BadSecurityPolicyRejected",
                               10)
    assert not demo.process.lines_matching("Traceback")
