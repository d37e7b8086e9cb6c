"""Config: YAML files loaded into frozen, validated dataclasses.

The loader and the types (which need numpy) are imported on first use of one of the names
below, so the modules that only add command-line options (:mod:`psn_daemon.config.rerun`,
``.stream``, ``.record``) stay cheap to import for ``psn-daemon --help``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from psn_daemon.lazy import lazy_exports

if TYPE_CHECKING:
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

_HOME = {
    "N_STATE": "psn_daemon.config.types",
    "STATE_NAMES": "psn_daemon.config.types",
    "CylinderConfig": "psn_daemon.config.types",
    "FilterConfig": "psn_daemon.config.types",
    "ProcessNoise": "psn_daemon.config.types",
    "PsnConfig": "psn_daemon.config.types",
    "SensorConfig": "psn_daemon.config.types",
    "load_calibration": "psn_daemon.config.loader",
    "load_config": "psn_daemon.config.loader",
    "loads_config": "psn_daemon.config.loader",
}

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


__getattr__ = lazy_exports(__name__, globals(), _HOME)
