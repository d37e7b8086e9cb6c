"""The simulated world: a scenario's object moving in front of a config's PSN. No I/O here.

``World(scenario, cfg)`` answers, at any board time ``t`` (s):

- :meth:`World.object_state`: the true object state ``(q1, q1_dot, q2, q2_dot, lambda)`` in the
  gripper frame G (mm, mm/s, dimensionless) -- the EKF state of eq. (3);
- :meth:`World.response`: the true, noiseless sensor signals in mV (the truth model of
  :mod:`psn_daemon.sim.truth`, evaluated through ^Si T_G and eq. (2));
- :meth:`World.sample`: those signals with noise and ADC quantisation, for offline runs.

Time arguments broadcast against the sensor axis (the last axis, length m), so each channel
can be sampled at its own multiplexed instant:

- a scalar ``t`` gives shape (m,), every sensor at ``t``;
- shape (m,) gives (m,), sensor i at ``t[i]`` (one multiplexed frame);
- shape (n, 1) gives (n, m), all sensors at each of n times; shape (n, m) gives sensor i at
  ``t[k, i]``. Use ``t[:, None]`` for a time series.

The sensor-frame helpers :meth:`World.sensor_response` and :meth:`World.sensor_sample` give
one sensor's truth for a cylinder centre at ``(u, w)`` in that sensor's own frame, as a
calibration sweep (paper Sec. 2.2) would measure it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from psn_daemon.config.loader import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import ConfigError
from psn_daemon.model.geometry import sensor_frame
from psn_daemon.model.measurement import SensorArray
from psn_daemon.sim.scenario import Scenario, load_scenario
from psn_daemon.sim.truth import TruthModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ObjectState:
    """True object state (eq. (3)'s x): centre ``q1, q2`` in G (mm), its velocity (mm/s) and the
    reflectance gain ``lam``. Fields are floats or arrays of the query's shape."""

    q1: FloatArray
    q1_dot: FloatArray
    q2: FloatArray
    q2_dot: FloatArray
    lam: FloatArray

    def as_vector(self) -> FloatArray:
        """``[q1, q1_dot, q2, q2_dot, lambda]`` stacked on a new last axis (shape (..., 5))."""
        return np.stack([np.asarray(v, dtype=float) for v in
                         (self.q1, self.q1_dot, self.q2, self.q2_dot, self.lam)], axis=-1)


class World:
    """A scenario's truth in front of a PSN. ``cfg`` defaults to the scenario's ``config``."""

    def __init__(self, scenario: Scenario, cfg: PsnConfig | None = None) -> None:
        self.scenario = scenario
        self.cfg = load_config(scenario.config_path) if cfg is None else cfg
        self.sensors = SensorArray.from_config(self.cfg)
        beta = self.sensors.beta.copy()
        names = list(self.cfg.sensor_names)
        for name, b in scenario.truth.betas.items():
            if name not in names:
                raise ConfigError(f"names no sensor of {self.cfg.source} "
                                  f"(sensors: {', '.join(names)})",
                                  path=scenario.source, key=f"truth.betas.{name}")
            beta[names.index(name)] = b
        self.truth = TruthModel(scenario.truth, beta, self.cfg.object.radius)

    @classmethod
    def from_file(cls, scenario_path: str | Path, cfg: PsnConfig | None = None) -> World:
        return cls(load_scenario(scenario_path), cfg)

    # -- properties -----------------------------------------------------------------------------

    @property
    def m(self) -> int:
        return self.sensors.m

    @property
    def sensor_names(self) -> tuple[str, ...]:
        return self.sensors.names

    @property
    def duration_s(self) -> float:
        return self.scenario.duration_s

    def rng(self) -> np.random.Generator:
        """A fresh generator seeded with the scenario's seed (same seed, same samples)."""
        return np.random.default_rng(self.scenario.seed)

    # -- truth ----------------------------------------------------------------------------------

    def object_state(self, t: ArrayLike) -> ObjectState:
        """True state at time(s) ``t`` (s); fields have ``t``'s shape."""
        t = np.asarray(t, dtype=float)
        q1, v1, q2, v2 = self.scenario.trajectory.state(t)
        return ObjectState(q1=q1, q1_dot=v1, q2=q2, q2_dot=v2,
                           lam=self.scenario.reflectance.value(t))

    def _channel_times(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=float)
        try:
            shape = np.broadcast_shapes(t.shape, (self.m,))
        except ValueError:
            raise ValueError(f"t must be a scalar or broadcast against the {self.m} sensors "
                             f"(shape (m,), (n, 1) or (n, m)); got shape {t.shape}") from None
        return np.broadcast_to(t, shape)

    def response(self, t: ArrayLike) -> FloatArray:
        """Noiseless true signals (mV) at ``t`` (s): scalar -> (m,); see the module docstring."""
        tb = self._channel_times(t)
        st = self.object_state(tb)
        s = self.sensors
        u, w = sensor_frame(st.q1, st.q2, s.sx, s.sy, s.cos_a, s.sin_a)  # ^Si T_G, Sec. 3
        return self.truth.response_uw(u, w, st.lam)

    def sample(self, t: ArrayLike, rng: np.random.Generator) -> FloatArray:
        """Noisy, quantised samples (mV) at ``t`` (s): :meth:`response` through the offline ADC."""
        return self.truth.digitise(self.response(t), rng)

    # -- sensor-frame helpers (calibration sweeps) ------------------------------------------------

    def sensor_index(self, sensor: int | str) -> int:
        if isinstance(sensor, str):
            if sensor not in self.sensor_names:
                raise KeyError(f"no sensor {sensor!r}; sensors: {', '.join(self.sensor_names)}")
            return self.sensor_names.index(sensor)
        if not -self.m <= sensor < self.m:
            raise IndexError(f"sensor index {sensor} out of range for {self.m} sensors")
        return int(sensor) % self.m

    def sensor_response(self, sensor: int | str, u: ArrayLike, w: ArrayLike,
                        lam: ArrayLike = 1.0) -> FloatArray:
        """One sensor's noiseless truth (mV) for a cylinder centre at ``(u, w)`` mm in that
        sensor's frame (``w`` along the line of sight, ``u`` lateral); broadcasts over u, w, lam."""
        return self.truth.response_uw(u, w, lam, sensor=self.sensor_index(sensor))

    def sensor_sample(self, sensor: int | str, u: ArrayLike, w: ArrayLike,
                      rng: np.random.Generator, lam: ArrayLike = 1.0) -> FloatArray:
        """:meth:`sensor_response` with the offline path's noise and quantisation, mV."""
        return self.truth.digitise(self.sensor_response(sensor, u, w, lam), rng)
