"""The simulated world (scenarios, trajectories, the true sensor response) and, beside it, the
simulated board. The world's maths does no I/O; :mod:`psn_daemon.sim.scenario` reads YAML."""

from psn_daemon.sim.scenario import (
    SCENARIO_SECTIONS,
    SCENARIO_SPEC,
    Scenario,
    load_scenario,
    loads_scenario,
)
from psn_daemon.sim.truth import TruthModel, TruthParams
from psn_daemon.sim.world import ObjectState, World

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
