"""Calibration grid sweep (paper Sec. 2.2): the cylinder stepped over a grid in one sensor's frame.

The paper calibrated each sensor by moving a white cylinder "in 1 mm steps" over a lateral
range of ±45 mm and a range of up to 250 mm in front of it, then dropping the points where the
line of sight misses the cylinder (``|u| > r``). The world's trajectory kinds have no raster, so
the scenario's top-level ``sweep:`` section (registered in
:data:`psn_daemon.sim.scenario.SCENARIO_SECTIONS`) describes one and :func:`apply_sweep`
replaces the scenario's trajectory (and ``duration_s``) with it. The simulated board does this
by itself; an offline user of :class:`~psn_daemon.sim.world.World` calls :func:`apply_sweep`.

.. code-block:: yaml

    sweep:
      sensor: s2                  # whose frame the grid is in (a sensor name of the config)
      lateral_mm: [-45.0, 45.0]   # u, lateral offset of the cylinder centre, mm
      range_mm: [35.0, 250.0]     # w, distance of the centre along the line of sight, mm
      step_mm: 1.0                # grid spacing in both axes, mm
      dwell_s: 0.02               # time at each grid point, s
      move_s: 0.0                 # time to move to the next point, s (0: a jump)

The raster is serpentine: ``w`` ascends row by row and ``u`` alternates direction, so every
move is one step. Grid point ``k`` (0-based, in :meth:`GridSweep.points` order) is held during
scenario time ``[k T, k T + dwell_s)`` with ``T = dwell_s + move_s``. SIM_TRUTH reports the
centre in the gripper frame G; :meth:`GridSweep.to_sensor_frame` maps it back to ``(u, w)``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.config.validate import Node
from psn_daemon.errors import ConfigError
from psn_daemon.sim.scenario import Scenario

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Longest scenario the loader accepts, s (scenario.py's limit on duration_s).
MAX_DURATION_S = 3600.0


@dataclass(frozen=True)
class SweepConfig:
    """The parsed ``sweep:`` section (see the module docstring); all lengths mm, times s."""

    sensor: str
    lateral_mm: tuple[float, float] = (-45.0, 45.0)
    range_mm: tuple[float, float] = (35.0, 250.0)
    step_mm: float = 1.0
    dwell_s: float = 0.02
    move_s: float = 0.0

    def grid(self) -> tuple[FloatArray, FloatArray]:
        """The grid axes ``(u values, w values)``, mm, endpoints included where they fall on it."""
        u = _axis(*self.lateral_mm, self.step_mm)
        w = _axis(*self.range_mm, self.step_mm)
        return u, w

    @property
    def n_points(self) -> int:
        u, w = self.grid()
        return int(u.size * w.size)

    @property
    def duration_s(self) -> float:
        return self.n_points * (self.dwell_s + self.move_s)


def _axis(lo: float, hi: float, step: float) -> FloatArray:
    n = math.floor((hi - lo) / step + 1e-9) + 1
    return lo + step * np.arange(n)


def parse_sweep(node: Node) -> SweepConfig | None:
    """Parse the ``sweep:`` section; absent (``{}`` or null) gives None (no sweep)."""
    if node.value is None or node.value == {}:
        return None
    f = node.mapping(required=("sensor",),
                     optional=("lateral_mm", "range_mm", "step_mm", "dwell_s", "move_s"))
    kw: dict[str, object] = {"sensor": f.get("sensor").as_str()}
    for key in ("lateral_mm", "range_mm"):
        if (n := f.opt(key)) is not None:
            lo, hi = n.as_floats(2, unit="mm")
            if not hi > lo:
                raise n.error(f"expected [low, high] with high > low, got {[lo, hi]}")
            if max(abs(lo), abs(hi)) > 1000.0:
                raise n.error(f"expected values within ±1000 mm, got {[lo, hi]}")
            kw[key] = (lo, hi)
    if (n := f.opt("step_mm")) is not None:
        kw["step_mm"] = n.as_float(lo=0.01, hi=100.0, unit="mm")
    if (n := f.opt("dwell_s")) is not None:
        kw["dwell_s"] = n.as_float(lo=0.0, lo_open=True, hi=60.0, unit="s")
    if (n := f.opt("move_s")) is not None:
        kw["move_s"] = n.as_float(lo=0.0, hi=60.0, unit="s")
    cfg = SweepConfig(**kw)  # type: ignore[arg-type]
    if cfg.range_mm[0] <= 0:
        raise f.get("range_mm").error("expected a range > 0 mm (the cylinder is in front of the sensor)")
    if cfg.n_points > 2_000_000:
        raise node.error(f"the grid has {cfg.n_points} points; use a coarser step_mm")
    if cfg.duration_s > MAX_DURATION_S:
        raise node.error(f"the sweep lasts {cfg.duration_s:.0f} s ({cfg.n_points} points x "
                         f"{cfg.dwell_s + cfg.move_s} s), more than {MAX_DURATION_S:.0f} s; "
                         "shorten dwell_s or coarsen step_mm")
    return cfg


@dataclass(frozen=True, eq=False)
class GridSweep:
    """A :class:`~psn_daemon.sim.trajectories.Trajectory`: the serpentine raster of a
    :class:`SweepConfig` in front of the sensor at ``origin`` (mm, G) looking along ``alpha``
    (rad, counter-clockwise from G's x-axis)."""

    cfg: SweepConfig
    origin: tuple[float, float]
    alpha: float

    def points(self) -> FloatArray:
        """Grid points in visiting order, shape (n, 2): ``(u, w)`` in the sensor frame, mm."""
        u, w = self.cfg.grid()
        rows = [np.column_stack([u if i % 2 == 0 else u[::-1], np.full(u.size, wi)])
                for i, wi in enumerate(w)]
        return np.vstack(rows)

    def to_gripper(self, u: ArrayLike, w: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Sensor-frame ``(u, w)`` to G's ``(q1, q2)``, mm (inverse of ^Si T_G, Sec. 3)."""
        c, s = math.cos(self.alpha), math.sin(self.alpha)
        u = np.asarray(u, dtype=float)
        w = np.asarray(w, dtype=float)
        return self.origin[0] + w * c - u * s, self.origin[1] + w * s + u * c

    def to_sensor_frame(self, q1: ArrayLike, q2: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """G's ``(q1, q2)`` to the sensor frame's ``(u, w)``, mm (^Si T_G, Sec. 3)."""
        c, s = math.cos(self.alpha), math.sin(self.alpha)
        dx = np.asarray(q1, dtype=float) - self.origin[0]
        dy = np.asarray(q2, dtype=float) - self.origin[1]
        return -s * dx + c * dy, c * dx + s * dy

    def point_index(self, t: ArrayLike) -> NDArray[np.int64]:
        """Index of the grid point being visited (or last left) at scenario time ``t`` (s)."""
        period = self.cfg.dwell_s + self.cfg.move_s
        n = self.cfg.n_points
        k = np.floor(np.asarray(t, dtype=float) / period).astype(np.int64)
        return np.clip(k, 0, n - 1)

    def state(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(q1, q1_dot, q2, q2_dot)`` in G at ``t`` (s): mm and mm/s; holds the ends outside."""
        t = np.asarray(t, dtype=float)
        pts = self.points()
        n = pts.shape[0]
        period = self.cfg.dwell_s + self.cfg.move_s
        k = self.point_index(t)
        phase = t - k * period
        nxt = np.minimum(k + 1, n - 1)
        moving = (self.cfg.move_s > 0) & (phase > self.cfg.dwell_s) & (k < n - 1) & (t >= 0)
        frac = np.where(moving, (phase - self.cfg.dwell_s) / max(self.cfg.move_s, 1e-12), 0.0)
        frac = np.clip(frac, 0.0, 1.0)
        u = pts[k, 0] + (pts[nxt, 0] - pts[k, 0]) * frac
        w = pts[k, 1] + (pts[nxt, 1] - pts[k, 1]) * frac
        q1, q2 = self.to_gripper(u, w)
        du = np.where(moving, (pts[nxt, 0] - pts[k, 0]) / max(self.cfg.move_s, 1e-12), 0.0)
        dw = np.where(moving, (pts[nxt, 1] - pts[k, 1]) / max(self.cfg.move_s, 1e-12), 0.0)
        c, s = math.cos(self.alpha), math.sin(self.alpha)
        return q1, dw * c - du * s, q2, dw * s + du * c


def sweep_for(cfg: SweepConfig, psn: PsnConfig, source: str = "<memory>") -> GridSweep:
    """The :class:`GridSweep` of ``cfg`` in front of its sensor of ``psn``."""
    names = psn.sensor_names
    if cfg.sensor not in names:
        raise ConfigError(f"names no sensor of {psn.source} (sensors: {', '.join(names)})",
                          path=source, key="sweep.sensor")
    s = psn.sensors[names.index(cfg.sensor)]
    return GridSweep(cfg, (s.x, s.y), s.alpha)


def apply_sweep(scenario: Scenario, psn: PsnConfig) -> Scenario:
    """``scenario`` with its trajectory and ``duration_s`` replaced by its ``sweep:`` (if any)."""
    cfg = scenario.sections.get("sweep")
    if cfg is None:
        return scenario
    traj = sweep_for(cfg, psn, scenario.source)
    log.info("calibration sweep of %s: %d points, %.0f s", cfg.sensor, cfg.n_points, cfg.duration_s)
    return dataclasses.replace(scenario, trajectory=traj, duration_s=cfg.duration_s)
