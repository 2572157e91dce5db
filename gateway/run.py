"""``cdpr-gateway run --config FILE``: the gateway as deployed (docs/RUNTIME.md, docs/DEPLOY.md).

Exit codes: 0 after SIGTERM/SIGINT (a last not-safe verdict was written to
every PLC); 2 for a config that is refused, detector parameters included
(the message names the file, the key and the reason); 1 when the gateway
cannot start (OPC-UA certificates or port, metrics port) or a robot's task
died of an unexpected error (after the last not-safe writes).
"""

from __future__ import annotations

import sys
from pathlib import Path

import click


@click.command("run")
@click.option("--config", "config_path", required=True, metavar="FILE.toml",
              type=click.Path(path_type=Path, dir_okay=False),
              help="Gateway configuration (docs/CONFIG.md).")
@click.option("--log-level", type=click.Choice(["DEBUG", "INFO", "WARNING", "ERROR"],
                                                case_sensitive=False), default=None,
              help="Overrides [runtime] log_level.")
@click.option("--speed", type=click.FloatRange(min=0.01, max=100.0), default=1.0,
              show_default=True,
              help="Only against a mock PLC run with the same --speed: divides poll and "
                   "write intervals so they stay the same in PLC time.")
def run_command(config_path: Path, log_level: str | None, speed: float) -> None:
    """Run the gateway: read torques, judge them, write verdicts to the PLC and OPC-UA."""
    import asyncio
    import logging

    from gateway.config import ConfigError, load_config
    from gateway.runtime.app import (
        GatewayFailed,
        GatewayStartError,
        configure_logging,
        run_gateway,
    )
    from gateway.runtime.pipeline import detector_params

    try:
        config = load_config(config_path)
        try:
            detector_params(config.detector)  # the method's own checks, before anything starts
        except ValueError as error:
            raise ConfigError(config_path, "detector", str(error)) from None
    except ConfigError as error:
        click.echo(f"Error: {error}", err=True)
        sys.exit(2)
    configure_logging(log_level or config.runtime.log_level)
    try:
        asyncio.run(run_gateway(config, speed=speed))
    except (GatewayStartError, GatewayFailed, ValueError) as error:
        logging.getLogger("gateway.runtime").error("event=failed reason=%r", str(error))
        click.echo(f"Error: {error}", err=True)
        sys.exit(1)
