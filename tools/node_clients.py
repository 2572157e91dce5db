"""Run the independent Node.js clients in tests/node/ as black boxes.

The clients (npm's ``ads-client`` v2 and v1, ``node-opcua-client``) are pinned
by ``tests/node/package-lock.json`` and installed by ``make node-clients``
(``make test`` runs it). A script in ``tests/node/`` gets its arguments as one
JSON object on the command line and prints one JSON object on its last line of
stdout; a non-zero exit is a failed client run.

Where node or the installed modules are missing, :func:`require` skips the test
with the reason, so a run without them shows as skipped, never as passed.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from typing import Any

import pytest

from tools import REPO

__all__ = ["NODE_DIR", "require", "run"]

NODE_DIR = REPO / "tests" / "node"
_STAMP = NODE_DIR / "node_modules" / ".installed"


def require() -> str:
    """The node executable; skips the calling test when the clients are not installed."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("independent clients: `node` is not on PATH (Node 20 is needed)")
    if not _STAMP.exists():
        pytest.skip(
            f"independent clients: {NODE_DIR / 'node_modules'} is not installed "
            "(`make node-clients` runs `npm ci`; it needs the npm registry)"
        )
    return node


def run(script: str, args: dict[str, Any], timeout: float = 60.0) -> dict[str, Any]:
    """Run ``tests/node/<script>`` with ``args``; its JSON result, or AssertionError."""
    node = require()
    proc = subprocess.run(
        [node, str(NODE_DIR / script), json.dumps(args)],
        cwd=NODE_DIR,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    lines = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not lines:
        raise AssertionError(
            f"{script} exited {proc.returncode}\nstdout:\n{proc.stdout[-4000:]}\n"
            f"stderr:\n{proc.stderr[-4000:]}"
        )
    return json.loads(lines[-1])
