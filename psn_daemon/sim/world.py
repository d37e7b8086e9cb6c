"""The simulated world: a scenario's object moving in front of a config's PSN. No I/O here.

``World(scenario, cfg)`` answers, at any board time ``t`` (s):

- :meth:`World.object_state`: the true object state ``(q1, q1_dot, q2, q2_dot, lambda)`` in the
  gripper frame G (mm, mm/s, dimensionless) -- the EKF state of eq. (3), where ``(q1, q2)`` is
  the object's reference point (a cylinder's centre, a plane's nearest point to G's origin, ...:
  :mod:`psn_daemon.sim.objects`);
- :meth:`World.response`: the true, noiseless sensor signals in mV (the truth model of
  :mod:`psn_daemon.sim.truth` at the distance and incidence where each line of sight meets the
  scenario's ``object:``, ray-cast by :mod:`psn_daemon.sim.objects`; by default the config's
  cylinder, for which this is eq. (2) through ^Si T_G);
- :meth:`World.sample`: those signals with noise and ADC quantisation, for offline runs.

The scenario's ``faults:`` that change signals (:mod:`psn_daemon.sim.faults`) act here too:
occlusions zero the true response (board and offline alike); stuck channels and ambient-light
steps, which the board's firmware and front end model for the daemon path, are applied by
:meth:`World.sample` for the offline path.

Time arguments broadcast against the sensor axis (the last axis, length m), so each channel
can be sampled at its own multiplexed instant:

- a scalar ``t`` gives shape (m,), every sensor at ``t``;
- shape (m,) gives (m,), sensor i at ``t[i]`` (one multiplexed frame);
- shape (n, 1) gives (n, m), all sensors at each of n times; shape (n, m) gives sensor i at
  ``t[k, i]``. Use ``t[:, None]`` for a time series.

The sensor-frame helpers :meth:`World.sensor_response` and :meth:`World.sensor_sample` give
one sensor's truth for a cylinder centre at ``(u, w)`` in that sensor's own frame, as a
calibration sweep (paper Sec. 2.2) would measure it (cylinder worlds only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from psn_daemon.config.loader import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import ConfigError
from psn_daemon.model.measurement import SensorArray
from psn_daemon.sim.board_config import BoardSimConfig
from psn_daemon.sim.electronics import ElectronicsConfig, ambient_level_mv, ambient_mv
from psn_daemon.sim.faults import FaultsConfig, StuckFault
from psn_daemon.sim.objects import Cylinder, Rays, Shape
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
    """A scenario's truth in front of a PSN. ``cfg`` defaults to the scenario's ``config``,
    ``faults`` to its ``faults:`` section."""

    def __init__(self, scenario: Scenario, cfg: PsnConfig | None = None,
                 faults: FaultsConfig | None = None) -> None:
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
        #: the object's shape: the scenario's ``object:``, else the config's cylinder
        self.shape: Shape = scenario.object or Cylinder(self.cfg.object.radius)
        s = self.sensors
        self.rays = Rays(s.sx, s.sy, s.cos_a, s.sin_a)
        radius = self.shape.radius if isinstance(self.shape, Cylinder) else self.cfg.object.radius
        self.truth = TruthModel(scenario.truth, beta, radius)
        self.faults = faults or scenario.sections.get("faults") or FaultsConfig()
        for key, ch in self.faults.channels():
            if ch >= self.m:
                raise ConfigError(f"channel {ch} does not exist: {self.cfg.source} has "
                                  f"{self.m} sensors (channels 0..{self.m - 1})",
                                  path=scenario.source, key=key)
        board = scenario.sections.get("board")
        #: the front end whose ambient model the offline ambient steps follow
        self.electronics: ElectronicsConfig = (board.electronics if isinstance(board, BoardSimConfig)
                                               else ElectronicsConfig())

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
        d, theta = self.shape.cast(st.q1, st.q2, self.rays)
        h = self.truth.response_dtheta(d, theta, st.lam,
                                       angle=self.shape.angle_factor(theta, self.truth.beta[:, 2]))
        for occ in self.faults.occlusions:
            ch = list(occ.channels)
            tc = tb[..., ch]
            blocked = tc >= occ.window.from_s
            if occ.window.until_s is not None:
                blocked &= tc < occ.window.until_s
            if blocked.any():
                h[..., ch] = np.where(blocked, 0.0, h[..., ch])
        return h

    def sample(self, t: ArrayLike, rng: np.random.Generator) -> FloatArray:
        """Noisy, quantised samples (mV) at ``t`` (s): :meth:`response` through the offline ADC,
        with the scenario's stuck channels and ambient-light steps."""
        tb = self._channel_times(t)
        h = self._with_ambient(self.response(tb), tb)
        y = self.truth.digitise(np.nan_to_num(h), rng)
        if self.faults.ambient_steps:
            y[np.isnan(h)] = np.nan
        for f in self.faults.stuck:
            on = f.active(tb[..., f.channel])
            if np.any(on):
                y[..., f.channel] = np.where(on, self._stuck_mv(f), y[..., f.channel])
        return y

    def _with_ambient(self, h: FloatArray, tb: FloatArray) -> FloatArray:
        """Offline, the change of the demodulator's ambient residual that the scenario's
        ambient steps cause (against ``board.electronics.ambient_mv``); NaN where the ambient
        light overloads the front end, as the daemon drops a channel flagged AMBIENT_OVERLOAD
        (:mod:`psn_daemon.daemon.convert`)."""
        steps = self.faults.ambient_steps
        if not steps:
            return h
        e = self.electronics
        h = h + e.ambient_rejection * (ambient_level_mv(tb, e, steps) - e.ambient_mv)
        return np.where(ambient_mv(tb, e, steps) > e.ambient_overload_mv, np.nan, h)

    def _stuck_mv(self, f: StuckFault) -> float:
        """What a stuck channel reads offline: its ``value_mv``, else its noiseless sample at
        the fault's start (NaN if the channel was overloaded then)."""
        if f.value_mv is not None:
            return f.value_mv
        tb = np.full(self.m, f.at_s)
        h = float(self._with_ambient(self.response(tb), tb)[f.channel])
        if h != h:
            return h
        p = self.truth.params
        if p.adc_lsb_mv > 0.0:
            h = round(h / p.adc_lsb_mv) * p.adc_lsb_mv
        return min(max(h, 0.0), p.adc_full_scale_mv)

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
        sensor's frame (``w`` along the line of sight, ``u`` lateral); broadcasts over u, w, lam.

        :raises ValueError: the world's object is not a cylinder (no sensor-frame centre).
        """
        if not isinstance(self.shape, Cylinder):
            raise ValueError(f"sensor_response places a cylinder in a sensor's frame; this world's "
                             f"object is a {self.shape.kind} (use response(t))")
        return self.truth.response_uw(u, w, lam, sensor=self.sensor_index(sensor))

    def sensor_sample(self, sensor: int | str, u: ArrayLike, w: ArrayLike,
                      rng: np.random.Generator, lam: ArrayLike = 1.0) -> FloatArray:
        """:meth:`sensor_response` with the offline path's noise and quantisation, mV."""
        return self.truth.digitise(self.sensor_response(sensor, u, w, lam), rng)
