"""Config: YAML files loaded into frozen, validated dataclasses."""

from psn_daemon.config.loader import load_calibration, load_config, loads_config
from psn_daemon.config.types import (
    N_STATE,
    STATE_NAMES,
    CylinderConfig,
    FilterConfig,
    ProcessNoise,
    PsnConfig,
    SensorConfig,
)

__all__ = [
    "N_STATE",
    "STATE_NAMES",
    "CylinderConfig",
    "FilterConfig",
    "ProcessNoise",
    "PsnConfig",
    "SensorConfig",
    "load_calibration",
    "load_config",
    "loads_config",
]
