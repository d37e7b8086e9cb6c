"""Frozen dataclasses of a loaded psn config. Units: mm, s, rad; signals in mV.

Frames:
- **G**, the gripper frame: the frame in which the object's state ``q1, q2`` is estimated.
- **S_i**, sensor *i*'s frame: origin at the centre of the sensor's face, ``w`` axis along the
  line of sight, ``u`` axis 90° counter-clockwise from it (so ``(u, w)`` play the roles of the
  paper's ``(q1, q3)`` in eq. (2) and Fig. 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from psn_daemon.errors import ConfigError

#: Names of the state vector ``x = [q1, q1_dot, q2, q2_dot, lambda]`` (paper, eq. (3)).
STATE_NAMES: tuple[str, ...] = ("q1", "q1_dot", "q2", "q2_dot", "lambda")
N_STATE = 5
#: default ``filter.update.iterate_above_mm``: plain update steps that move (q1, q2) by less
#: than this are not iterated (docs/filter.md § The iterated update)
DEFAULT_ITERATE_ABOVE_MM = 0.5


@dataclass(frozen=True)
class CylinderConfig:
    """The ``object:`` section: the object model the filter assumes (docs/config.md).

    :param radius: in mm. ``cylinder``: the known radius (the paper's cylinder is 65.5 mm
        across, so 32.75 mm). ``cylinder_radius``: the radius state's start. ``plane``: the
        size the tools that assume a cylinder (the acquisition's grid search, the simulated
        world's default object) use. Default for the last two: the middle of ``radius_range``.
    :param model: ``cylinder`` (fixed radius), ``cylinder_radius`` (radius estimated as a 6th
        state), ``plane`` (a flat surface) or ``corner`` (two faces meeting at an edge, its
        orientation a 6th state); see :mod:`psn_daemon.model.objects`.
    :param radius_range: ``cylinder_radius``: the radii the model covers, mm (the filter keeps
        its estimate in it).
    :param radius_sigma: ``cylinder_radius``: the radius's prior σ, mm.
    :param radius_psd: ``cylinder_radius``: the radius's random walk, mm²/s.
    :param theta_max_deg: ``cylinder_radius``, ``plane``, ``corner``: the largest incidence
        in the model's domain, deg (eq. (1)'s angle law holds to about 65°).
    :param corner_angle_deg: ``corner``: the angle between its two faces, deg (a box: 90).
    :param candidates: the models the object may be, for recognition
        (:mod:`psn_daemon.estimation.bank`): empty when the model is pinned (``model``);
        otherwise ``model`` is the first of them.
    """

    radius: float
    surface: str = ""
    model: str = "cylinder"
    radius_range: tuple[float, float] = (10.0, 80.0)
    radius_sigma: float = 17.5
    radius_psd: float = 1.0
    theta_max_deg: float = 65.0
    candidates: tuple[str, ...] = ()
    corner_angle_deg: float = 90.0

    @property
    def n_state(self) -> int:
        """Length of the filter's state for this model (5, or 6 with the radius)."""
        return 6 if self.model in ("cylinder_radius", "corner") else N_STATE


#: What the ``object:`` section configures: an object model, of which a cylinder is one.
ObjectConfig = CylinderConfig


@dataclass(frozen=True)
class SensorConfig:
    """One proximity sensor: its mounting pose in G and its eq. (1) calibration.

    :param x, y: centre of the sensor's face in G, mm.
    :param alpha: direction of the line of sight, rad, counter-clockwise from G's x-axis.
    :param beta: ``(beta1, beta2, beta3, beta4)`` of eq. (1): gain in mV·mm^beta2, the distance
        exponent (dimensionless), the angle factor (dimensionless) and the distance offset in mm.
    :param noise_var: measurement noise variance, mV².
    """

    name: str
    x: float
    y: float
    alpha: float
    beta: tuple[float, float, float, float]
    noise_var: float

    def transform(self) -> np.ndarray:
        """The paper's ^Si T_G (Sec. 3): 3×3 homogeneous matrix mapping G to S_i.

        ``[u, w, 1]^T = T @ [q1, q2, 1]^T``, where ``w`` is the range along the line of sight
        and ``u`` the lateral offset (90° counter-clockwise of the line of sight).
        """
        from psn_daemon.model.geometry import sensor_transform  # model imports config

        return sensor_transform(self.x, self.y, self.alpha)


@dataclass(frozen=True)
class ProcessNoise:
    """How Q is built for a step of length tau (see :mod:`psn_daemon.estimation.tuning`).

    - ``cwna`` (default): continuous white-noise acceleration per axis, spectral densities
      ``accel_psd`` in mm²/s³, plus a random walk on lambda with ``lambda_psd`` in 1/s.
    - ``per_step``: the paper's diagonal Q, given per step at ``step_rate_hz`` and converted to
      a rate (Q_step · step_rate_hz per second), so that ``Q(tau) = Q_step · tau · step_rate_hz``.
    """

    model: Literal["cwna", "per_step"]
    accel_psd: tuple[float, float] = (0.0, 0.0)
    lambda_psd: float = 0.0
    per_step: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    step_rate_hz: float = 1000.0


@dataclass(frozen=True)
class FilterConfig:
    """EKF tuning.

    :param rate_hz: nominal sample rate of the board, Hz.
    :param process_noise: the Q model.
    :param r: per-sensor measurement variance in mV², overriding each sensor's ``noise_var``;
        None means use the sensors' own values.
    :param x0: initial state ``[q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]``, optional:
        the supervisor acquires the object from the data and tries ``x0``, where given, as one
        more start; a filter started on its own (:meth:`start_state`) needs it.
    :param p0: initial covariance diagonal, in the squares of those units.
    :param gate_mahalanobis2: a measurement whose squared Mahalanobis distance
        ``nu_i² / S_ii`` exceeds this is gated out of the update; None disables gating.
    :param max_gap_s: a gap in board time longer than this re-initialises the filter, s.
    :param preset: the name of the preset the tuning came from (``paper`` or ``default``).
    :param update_iterations: Gauss-Newton iterations of the measurement update (YAML
        ``update.iterations``). 1 is the paper's EKF, eqs. (3)-(5), exactly; more makes it the
        iterated EKF of Bell & Cathey (1993), relinearising h at each iterate with step halving
        (:mod:`psn_daemon.estimation.iekf`).
    :param update_tol_mm: the iteration stops when a step moves the position by less than
        this, mm (YAML ``update.tol_mm``).
    :param update_iterate_above_mm: with ``update_iterations > 1``, the plain eq. (5) step is
        the answer when it moves (q1, q2) by less than this, mm (YAML
        ``update.iterate_above_mm``); only larger steps are iterated (docs/filter.md § The iterated
        update).
    """

    rate_hz: float
    process_noise: ProcessNoise
    r: tuple[float, ...] | None
    x0: tuple[float, float, float, float, float] | None
    p0: tuple[float, float, float, float, float]
    gate_mahalanobis2: float | None = None
    max_gap_s: float = 0.5
    preset: str = "default"
    update_iterations: int = 1
    update_tol_mm: float = 1e-3
    update_iterate_above_mm: float = DEFAULT_ITERATE_ABOVE_MM

    def start_state(self) -> tuple[float, float, float, float, float]:
        """``x0`` for a filter started on its own, without the supervisor (a bare EKF's
        reset, the paper's experiments run on the EKF alone).

        :raises ConfigError: the config gives no ``filter.x0``.
        """
        if self.x0 is None:
            raise ConfigError("not set, and this filter runs without the supervisor, which "
                              "starts the filter from the data: give filter.x0 [q1 mm, q1_dot "
                              "mm/s, q2 mm, q2_dot mm/s, lambda], or a start state to reset(), "
                              "or run the filter through "
                              "psn_daemon.estimation.supervisor.Supervisor", key="filter.x0")
        return self.x0


@dataclass(frozen=True)
class PsnConfig:
    """A whole validated config. ``sections`` holds the optional daemon sections as parsed
    by their own modules (board link, stream, recording, rerun), keyed by section name."""

    object: CylinderConfig
    sensors: tuple[SensorConfig, ...]
    filter: FilterConfig
    source: str = "<memory>"
    text: str = ""
    sections: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def sensor_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sensors)

    def r_diag(self) -> np.ndarray:
        """Measurement variance per sensor, mV² (the diagonal of R)."""
        if self.filter.r is not None:
            return np.asarray(self.filter.r, dtype=float)
        return np.array([s.noise_var for s in self.sensors], dtype=float)
