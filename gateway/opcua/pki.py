"""The OPC-UA server's certificates: its own key pair (made on first start, checked on
every start) and the trust store of client certificates.

The key and certificate are created only when both are missing (RSA 2048, self-signed,
the application URI and the hosts in the subjectAltName, the key owner-only from its
first byte); afterwards they are reused, and a missing partner, an exposed key, a key
that does not belong to the certificate, an expired certificate or one that names
other hosts refuses the start with :class:`~gateway.errors.FlagServerError`.
"""

from __future__ import annotations

import datetime
import ipaddress
import logging
import os
import socket
from pathlib import Path
from urllib.parse import urlparse

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto import cert_gen
from asyncua.crypto.truststore import TrustStore
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

from gateway.config import OpcUaConfig, exposed_secret
from gateway.errors import FlagServerError

__all__ = ["ensure_server_certificate", "load_trust_store", "refuse_every_certificate"]

_logger = logging.getLogger("gateway.opcua_server")

_CERT_VALID_DAYS = 5 * 365


def _endpoint_host(endpoint: str) -> str:
    return urlparse(endpoint).hostname or "localhost"


def _is_address(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def ensure_server_certificate(config: OpcUaConfig) -> None:
    """Create the key and self-signed certificate if both are missing; check them otherwise."""
    cert_path, key_path = config.certificate, config.private_key
    if not cert_path.exists() and not key_path.exists():
        _create_server_certificate(config)
        return
    for path, key in ((cert_path, "opcua.certificate"), (key_path, "opcua.private_key")):
        if not path.is_file():
            raise FlagServerError(
                f"{key} = {path} is missing while its partner exists; restore it, or delete both "
                "to have a new certificate made (clients must then trust the new one)"
            )
    # Refused, not warned: whoever can read the key can pose as the gateway to every HMI.
    exposed = exposed_secret(key_path)
    if exposed:
        raise FlagServerError(f"opcua.private_key {key_path}: {exposed}")
    try:
        cert = x509.load_der_x509_certificate(cert_path.read_bytes())
        private_key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise FlagServerError(
            f"cannot load the server certificate or key ({cert_path}, {key_path}): {exc}"
        ) from exc
    if cert.public_key().public_numbers() != private_key.public_key().public_numbers():  # type: ignore[union-attr]
        raise FlagServerError(
            f"opcua.private_key {key_path} does not belong to opcua.certificate {cert_path}"
        )
    if cert.not_valid_after_utc < datetime.datetime.now(datetime.UTC):
        raise FlagServerError(
            f"opcua.certificate {cert_path} expired on {cert.not_valid_after_utc:%Y-%m-%d}"
        )
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        san = x509.SubjectAlternativeName([])
    if config.application_uri not in san.get_values_for_type(x509.UniformResourceIdentifier):
        raise FlagServerError(
            f"opcua.certificate {cert_path} is not made for "
            f"opcua.application_uri {config.application_uri!r}"
        )
    missing = [host for host in config.certificate_hosts if _host_name(host) not in san]
    if missing:
        raise FlagServerError(
            f"opcua.certificate {cert_path} does not name {', '.join(missing)} of "
            "opcua.certificate_hosts in its subjectAltName; delete it and opcua.private_key to "
            "have a new pair made (clients must then trust the new certificate)"
        )


def _host_name(host: str) -> x509.GeneralName:
    """A subjectAltName entry for a host: IPAddress for an address, DNSName otherwise."""
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _create_server_certificate(config: OpcUaConfig) -> None:
    alt_names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(config.application_uri)]
    endpoint_host = _endpoint_host(config.endpoint)
    hosts = [socket.gethostname(), *config.certificate_hosts]
    if not (_is_address(endpoint_host) and ipaddress.ip_address(endpoint_host).is_unspecified):
        hosts.append(endpoint_host)  # 0.0.0.0 names no host
    for host in hosts:
        name = _host_name(host)
        if name not in alt_names:
            alt_names.append(name)
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key,
        "cdpr-gateway",
        {"organizationName": "cdpr-gateway"},
        alt_names,
        extended=[ExtendedKeyUsageOID.SERVER_AUTH],
        days=_CERT_VALID_DAYS,
    )
    config.private_key.parent.mkdir(parents=True, exist_ok=True)
    config.certificate.parent.mkdir(parents=True, exist_ok=True)
    # The key is written owner-only from the first byte.
    fd = os.open(config.private_key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as key_file:
        key_file.write(cert_gen.dump_private_key_as_pem(key))
    config.certificate.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    _logger.info(
        "OPC-UA: created server certificate %s for %s", config.certificate, config.application_uri
    )


async def load_trust_store(trusted_dir: Path) -> TrustStore | None:
    """The client certificates in ``trusted_dir``, or None when it holds none."""
    if not trusted_dir.is_dir() or not any(
        p.suffix.lower() in (".der", ".pem") for p in trusted_dir.iterdir()
    ):
        return None
    store = TrustStore([trusted_dir], [])
    try:
        await store.load()
    except ValueError as exc:
        raise FlagServerError(
            f"opcua.trusted_dir {trusted_dir}: unreadable certificate ({exc})"
        ) from exc
    return store


async def refuse_every_certificate(cert: x509.Certificate, app: ua.ApplicationDescription) -> None:
    raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)

