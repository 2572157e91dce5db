"""Fixtures of the OPC-UA lock-down tests: the flag server built from config/gateway.toml.

Helpers live in ``tools/opcua_pki.py`` (the shared harness). Addresses 127.0.0.130..134 for
this fixture, 127.0.0.185..194 for the servers and gateway processes of
``test_opcua_abuse.py`` and ``test_opcua_node_clients.py``.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio

from gateway.config import load_config
from gateway.opcua.server import FlagServer
from tools.addresses import free_port
from tools.opcua_pki import (
    Production,
    make_client_identity,
    next_address,
    production_config_file,
)


@pytest.fixture(scope="session")
def pki_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("production")


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def production(pki_folder: Path) -> AsyncIterator[Production]:
    ip = next_address()
    port = free_port(ip)
    folder = pki_folder / f"{ip}-{port}"
    (folder / "pki" / "trusted").mkdir(parents=True)
    clients = folder / "clients"
    clients.mkdir()
    trusted = make_client_identity(clients, "hmi")
    expired = make_client_identity(clients, "old-hmi", expired=True)
    stranger = make_client_identity(clients, "stranger")
    for identity in (trusted, expired):
        (folder / "pki" / "trusted" / identity.certificate.name).write_bytes(
            identity.certificate.read_bytes())
    config = load_config(production_config_file(folder, ip, port))
    assert config.opcua.allow_insecure_read is False
    calls: list[str] = []
    server = FlagServer(config.opcua, [r.name for r in config.robots],
                        on_recalibrate=lambda robot, _user: calls.append(robot))
    async with server:
        yield Production(server, config, config.opcua.endpoint, ip, port, trusted, expired,
                         stranger, calls)


