"""Command line of the mock CX5130: ``cdpr-plc-mock``."""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cdpr-gateway")
def main() -> None:
    """Mock Beckhoff CX5130 for the cdpr-gateway: torque simulator, recording
    replay, real ADS and OPC-UA servers on loopback."""
