"""The gateway runtime: the parts joined into one process (docs/RUNTIME.md).

Data flows PLC -> source -> pipeline -> sinks:

- :mod:`gateway.runtime.pipeline`: per-robot, per-stop detectors and the rules
  for a safe verdict (pure: no network, only model files);
- :mod:`gateway.runtime.robot`: one robot's job (poll, judge, write) and publisher;
- :mod:`gateway.runtime.metrics`: the Prometheus metrics;
- :mod:`gateway.runtime.app`: the whole process (config, robots, the OPC-UA
  server's process, metrics endpoint, signals): :func:`run_gateway`.
"""

from gateway.runtime.app import GatewayStartError, configure_logging, run_gateway, scaled_robot
from gateway.runtime.metrics import GatewayMetrics
from gateway.runtime.models import model_path
from gateway.runtime.pipeline import PipelineOutput, RobotPipeline, detector_params
from gateway.runtime.robot import RobotRuntime

__all__ = [
    "GatewayMetrics",
    "GatewayStartError",
    "PipelineOutput",
    "RobotPipeline",
    "RobotRuntime",
    "configure_logging",
    "detector_params",
    "model_path",
    "run_gateway",
    "scaled_robot",
]
