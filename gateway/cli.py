"""Command line of the gateway: ``cdpr-gateway``.

Each sub-command lives in the module that owns its job; this file only
assembles them, so ``--help`` stays fast (heavy imports happen inside the
commands).
"""

from __future__ import annotations

import click

from gateway.config import config_command
from gateway.demo import demo_command
from gateway.evaluate import evaluate_command
from gateway.run import run_command
from gateway.sweep import sweep_command


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cdpr-gateway")
def main() -> None:
    """Edge gateway for cable-driven parallel robots: torque anomaly detection
    beside a TwinCAT 3 controller."""


main.add_command(config_command)
main.add_command(demo_command)
main.add_command(evaluate_command)
main.add_command(run_command)
main.add_command(sweep_command)
