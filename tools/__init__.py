"""The harness the tests and the benchmarks share (not part of the installed package).

Run from the repository root: pytest puts it on the path (``pythonpath`` in
pyproject.toml), and ``python -m benchmarks ...`` runs from there.

- :mod:`tools.addresses`: loopback addresses per pytest-xdist worker, free ports;
- :mod:`tools.waiting`: :func:`~tools.waiting.wait_until` a condition holds;
- :mod:`tools.gateway_process`: ``cdpr-gateway run`` in a subprocess, its config and log;
- :mod:`tools.gateway_log`: figures parsed from the gateway's log lines;
- :mod:`tools.plc_watcher`: an independent pyads client of what reaches the PLC;
- :mod:`tools.opcua_flags`: the gateway's OPC-UA flags, read as an HMI would;
- :mod:`tools.process_usage`: CPU time and resident memory of a process (``/proc``);
- :mod:`tools.recordings`: simulated recordings (``cdpr-plc-mock simulate``);
- :mod:`tools.fleet`: N mock PLCs and one gateway over all of them;
- :mod:`tools.noise`: coloured (AR(1)) measurement noise;
- :mod:`tools.fault_proxy`, :mod:`tools.node_clients`, :mod:`tools.opcua_pki`,
  :mod:`tools.opcua_flood`, :mod:`tools.opcua_load`: link faults, independent Node
  clients, client PKI, and OPC-UA load programs.
"""

from pathlib import Path

#: The repository root (this package's parent).
REPO = Path(__file__).resolve().parents[1]
