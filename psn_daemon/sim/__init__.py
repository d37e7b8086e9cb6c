"""The simulated world (scenarios, trajectories, the true sensor response) and, beside it, the
simulated board. The world's maths does no I/O; :mod:`psn_daemon.sim.scenario` reads YAML.

The names below are imported on first use: the world needs scipy, and
:mod:`psn_daemon.sim.process` (which ``psn-daemon run --sim`` imports) does not.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from psn_daemon.lazy import lazy_exports

if TYPE_CHECKING:
    from psn_daemon.sim.scenario import (
        SCENARIO_SECTIONS,
        SCENARIO_SPEC,
        Scenario,
        load_scenario,
        loads_scenario,
    )
    from psn_daemon.sim.truth import TruthModel, TruthParams
    from psn_daemon.sim.world import ObjectState, World

_HOME = {
    "SCENARIO_SECTIONS": "psn_daemon.sim.scenario",
    "SCENARIO_SPEC": "psn_daemon.sim.scenario",
    "Scenario": "psn_daemon.sim.scenario",
    "load_scenario": "psn_daemon.sim.scenario",
    "loads_scenario": "psn_daemon.sim.scenario",
    "TruthModel": "psn_daemon.sim.truth",
    "TruthParams": "psn_daemon.sim.truth",
    "ObjectState": "psn_daemon.sim.world",
    "World": "psn_daemon.sim.world",
}

__all__ = [
    "SCENARIO_SECTIONS",
    "SCENARIO_SPEC",
    "ObjectState",
    "Scenario",
    "TruthModel",
    "TruthParams",
    "World",
    "load_scenario",
    "loads_scenario",
]


__getattr__ = lazy_exports(__name__, globals(), _HOME)
