"""Object models: what the sensors look at, each with its h(x), analytic H and domain (eq. (4)).

An :class:`ObjectModel` says how a state ``x`` of eq. (3) (extended by shape states where the
model has them) turns into each sensor's ``(d, theta)`` and, through eq. (1), into its signal.
Three models, frozen dataclasses:

========================  ========  ==========================================================
kind                      n_state   state
========================  ========  ==========================================================
``cylinder``              5         ``[q1, q1_dot, q2, q2_dot, lambda]``: the centre of a
                                    cylinder of known radius (the paper's model, eq. (2))
``cylinder_radius``       6         the same plus ``x[5] = r`` (mm), the radius estimated
``plane``                 5         ``(q1, q2)`` the flat surface's nearest point to G
                                    (:mod:`psn_daemon.model.plane`)
``corner``                6         ``(q1, q2)`` the edge where two faces meet (a box seen
                                    from above), ``x[5] = psi`` the direction into it
                                    (:mod:`psn_daemon.model.corner`)
========================  ========  ==========================================================

Why a radius *state* rather than a bank of fixed radii: a bank covering 10–80 mm to ±2 mm
needs some 18 filters, while the recognition bank must cost at most 4× one fast step at 4
sensors; one 6-state filter costs little more than one 5-state step (``tools/bench_ekf.py``'s
``cylinder_radius`` row beside the fixed cylinder's) and finds the radius through ``∂h/∂r`` of
eq. (2), which sensors seeing the cylinder off their line of sight make informative. Its
radius is a random walk (``object.radius_psd``) kept in ``object.radius_range`` by the
filters.

What every model provides (the :class:`ObjectModel` protocol), for the filters, the
recognition bank, the simulator and the analysis tools alike:

- ``kind``, ``n_state``, ``state_names`` and ``h_cols`` (the columns of H that can be non-zero:
  h never depends on the velocities);
- ``shape(x)``: its shape parameters at a state (``radius`` mm; ``rho`` mm and ``phi`` rad for
  the plane) and ``outline(x)``, points of its boundary in G for drawing;
- ``measure(x, arr)``: the vectorised h (m,), H (m, n_state), per-sensor ``valid``, ``theta``
  and ``d`` (a :class:`~psn_daemon.model.measurement.Measurement`; rows out of model are zero,
  never NaN or inf, whatever ``x``). Every model's domain lies inside eq. (1)'s,
  ``d + beta4 > 0`` and ``cos(beta3 theta) > 0`` (:mod:`psn_daemon.model.sensor`): no model
  ever predicts a negative signal;
- ``scalar_row`` and ``scalar_consts``: the per-sensor form in Python floats for the scalar
  filter, tested against ``measure``. For a 5-state model it is called
  ``scalar_row(q1, q2, lambda, sx, sy, cos_a, sin_a, b1, b2, b3, b4, *scalar_consts)`` and
  returns ``(h, dh/dq1, dh/dq2, dh/dlambda)``; for a 6-state model
  ``scalar_row(q1, q2, lambda, x5, sx, sy, cos_a, sin_a, b1, b2, b3, b4, *scalar_consts)``
  (three constants) returning also ``dh/dx5``; None where the sensor is out of model.
- 6-state models also name their sixth state for the filters: ``x5_start`` and ``x5_sigma``
  (its prior), ``x5_psd`` (its random walk, unit²/s) and ``x5_range`` (where the filters keep
  it; unbounded for the corner's orientation).

:func:`object_model` builds the model a config's ``object:`` section names. Units: mm, s, rad,
mV throughout; frames as in :mod:`psn_daemon.config.types`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from psn_daemon.model.corner import CORNER_ANGLE_DEG, EDGE_MARGIN_MM, corner_row, corner_rows
from psn_daemon.model.cylinder import cylinder_row, cylinder_row_r, cylinder_rows
from psn_daemon.model.plane import RHO_MIN_MM, THETA_MAX_DEG, plane_row, plane_rows

if TYPE_CHECKING:
    from psn_daemon.config.types import CylinderConfig, PsnConfig
    from psn_daemon.model.measurement import Measurement, SensorArray

FloatArray = NDArray[np.float64]

#: The state names of eq. (3) and the radius state.
STATE5: tuple[str, ...] = ("q1", "q1_dot", "q2", "q2_dot", "lambda")
STATE6: tuple[str, ...] = (*STATE5, "r")
#: the radius range the estimated-radius model covers by default, mm
RADIUS_RANGE_MM: tuple[float, float] = (10.0, 80.0)
#: default random-walk spectral density of the radius state, mm²/s
RADIUS_PSD = 1.0


class ObjectModel(Protocol):
    """What an object model provides (module docstring)."""

    kind: ClassVar[str]
    n_state: ClassVar[int]
    state_names: ClassVar[tuple[str, ...]]
    h_cols: ClassVar[tuple[int, ...]]

    @property
    def scalar_row(self) -> Callable[..., tuple[float, ...] | None]: ...

    @property
    def scalar_consts(self) -> tuple[float, ...]: ...

    def shape(self, x: FloatArray) -> dict[str, float]: ...

    def outline(self, x: FloatArray, n: int = 64) -> FloatArray: ...

    def measure(self, x: FloatArray, arr: SensorArray) -> Measurement: ...


def _measurement(arr: SensorArray, n_state: int, cols: dict[int, FloatArray], h: FloatArray,
                 valid: Any, u: FloatArray, w: FloatArray, theta: FloatArray, d: FloatArray
                 ) -> Measurement:
    from psn_daemon.model.measurement import Measurement

    H = np.zeros((arr.m, n_state))
    for j, col in cols.items():
        H[:, j] = col
    return Measurement(h=h, H=H, valid=valid, u=u, w=w, theta=theta, d=d)


def _circle(cx: float, cy: float, r: float, n: int) -> FloatArray:
    th = np.linspace(0.0, 2.0 * math.pi, n)
    return np.column_stack([cx + r * np.cos(th), cy + r * np.sin(th)])


@dataclass(frozen=True)
class Cylinder:
    """A cylinder of known radius (mm) seen in the plane as a circle: the paper's model,
    eqs. (1), (2) (:mod:`psn_daemon.model.cylinder`). Out of model: ``|u| >= r``,
    ``d + beta4 <= 0`` or ``cos(beta3 theta) <= 0``."""

    radius: float
    kind: ClassVar[str] = "cylinder"
    n_state: ClassVar[int] = 5
    state_names: ClassVar[tuple[str, ...]] = STATE5
    h_cols: ClassVar[tuple[int, ...]] = (0, 2, 4)

    @property
    def scalar_row(self) -> Callable[..., tuple[float, ...] | None]:
        return cylinder_row

    @property
    def scalar_consts(self) -> tuple[float, ...]:
        return (self.radius, self.radius * self.radius)

    def shape(self, x: FloatArray) -> dict[str, float]:
        return {"radius": self.radius}

    def outline(self, x: FloatArray, n: int = 64) -> FloatArray:
        """The circle, (n, 2) points in G, mm."""
        return _circle(float(x[0]), float(x[2]), self.radius, n)

    def measure(self, x: FloatArray, arr: SensorArray) -> Measurement:
        """h (mV) and H (m, 5) at ``x`` (eqs. (1), (2) through ^Si T_G)."""
        b = arr.beta
        with np.errstate(all="ignore"):
            c = cylinder_rows(float(x[0]), float(x[2]), float(x[4]), self.radius, arr.sx,
                              arr.sy, arr.cos_a, arr.sin_a, b[:, 0], b[:, 1], b[:, 2], b[:, 3])
        return _measurement(arr, 5, {0: c.dq1, 2: c.dq2, 4: c.dlam}, c.h, c.valid, c.u, c.w,
                            c.theta, c.d)


@dataclass(frozen=True)
class CylinderRadius:
    """A cylinder whose radius is the 6th state ``x[5] = r`` (mm), estimated.

    h is eq. (2) at ``r = x[5]``; H gains ``∂h/∂r`` from ``theta = asin(u / r)``,
    ``d = w - r cos(theta)``. Out of model: as :class:`Cylinder`, incidence beyond
    ``theta_max_deg`` as for :class:`Plane` (``|u| >= r sin(theta_max)``: sensors at the
    object's side see it at grazing incidence, where eq. (1)'s angle law fails;
    :mod:`psn_daemon.model.cylinder`), and every sensor when ``r <= 0``. ``radius_range``
    (mm) is where the model is meant to hold (the filters keep the estimate in it),
    ``radius0`` the start and ``radius_sigma`` its prior σ (mm), ``radius_psd`` the radius's
    random walk (mm²/s).
    """

    radius_range: tuple[float, float] = RADIUS_RANGE_MM
    radius0: float = 0.5 * (RADIUS_RANGE_MM[0] + RADIUS_RANGE_MM[1])
    radius_sigma: float = 0.25 * (RADIUS_RANGE_MM[1] - RADIUS_RANGE_MM[0])
    radius_psd: float = RADIUS_PSD
    theta_max_deg: float = THETA_MAX_DEG
    kind: ClassVar[str] = "cylinder_radius"
    n_state: ClassVar[int] = 6
    state_names: ClassVar[tuple[str, ...]] = STATE6
    h_cols: ClassVar[tuple[int, ...]] = (0, 2, 4, 5)

    @property
    def sin_max(self) -> float:
        """``sin(theta_max)``, the domain's bound on ``|u| / r``."""
        return math.sin(math.radians(self.theta_max_deg))

    @property
    def scalar_row(self) -> Callable[..., tuple[float, ...] | None]:
        return cylinder_row_r

    @property
    def scalar_consts(self) -> tuple[float, ...]:
        return (self.sin_max, 0.0, 0.0)

    # the sixth state, as every 6-state model names it for the filters
    @property
    def x5_start(self) -> float:
        return self.radius0

    @property
    def x5_sigma(self) -> float:
        return self.radius_sigma

    @property
    def x5_psd(self) -> float:
        return self.radius_psd

    @property
    def x5_range(self) -> tuple[float, float]:
        return self.radius_range

    def clamp_radius(self, r: float) -> float:
        """``r`` kept in ``radius_range`` (mm)."""
        lo, hi = self.radius_range
        return min(max(r, lo), hi)

    def shape(self, x: FloatArray) -> dict[str, float]:
        return {"radius": float(x[5])}

    def outline(self, x: FloatArray, n: int = 64) -> FloatArray:
        """The circle of the estimated radius, (n, 2) points in G, mm."""
        return _circle(float(x[0]), float(x[2]), max(float(x[5]), 0.0), n)

    def measure(self, x: FloatArray, arr: SensorArray) -> Measurement:
        """h (mV) and H (m, 6) at ``x`` (``x[5]`` the radius, mm)."""
        r = float(x[5])
        b = arr.beta
        if not 0.0 < r < math.inf:
            m = arr.m
            z = np.zeros(m)
            return _measurement(arr, 6, {}, z, np.zeros(m, dtype=bool), z, z, z, z)
        with np.errstate(all="ignore"):
            c = cylinder_rows(float(x[0]), float(x[2]), float(x[4]), r, arr.sx, arr.sy,
                              arr.cos_a, arr.sin_a, b[:, 0], b[:, 1], b[:, 2], b[:, 3],
                              radius_partial=True, sin_max=self.sin_max)
        assert c.dr is not None
        return _measurement(arr, 6, {0: c.dq1, 2: c.dq2, 4: c.dlam, 5: c.dr}, c.h, c.valid,
                            c.u, c.w, c.theta, c.d)


@dataclass(frozen=True)
class Plane:
    """A flat surface, a line in the gripper plane (:mod:`psn_daemon.model.plane`): ``(q1,
    q2)`` is its nearest point to G. Out of model: incidence beyond ``theta_max_deg``,
    ``d + beta4 <= 0``, ``cos(beta3 theta) <= 0``, or the surface within ``RHO_MIN_MM`` of
    G."""

    theta_max_deg: float = THETA_MAX_DEG
    kind: ClassVar[str] = "plane"
    n_state: ClassVar[int] = 5
    state_names: ClassVar[tuple[str, ...]] = STATE5
    h_cols: ClassVar[tuple[int, ...]] = (0, 2, 4)

    @property
    def cos_max(self) -> float:
        return math.cos(math.radians(self.theta_max_deg))

    @property
    def scalar_row(self) -> Callable[..., tuple[float, ...] | None]:
        return plane_row

    @property
    def scalar_consts(self) -> tuple[float, ...]:
        return (self.cos_max, 0.0)

    def shape(self, x: FloatArray) -> dict[str, float]:
        """``rho``: distance from G (mm); ``phi``: direction of the normal (rad from G's x)."""
        return {"rho": math.hypot(float(x[0]), float(x[2])),
                "phi": math.atan2(float(x[2]), float(x[0]))}

    def outline(self, x: FloatArray, n: int = 64, half_length: float = 100.0) -> FloatArray:
        """A segment of the line, ``half_length`` (mm) either side of its nearest point,
        (n, 2) points in G (empty when the state is within RHO_MIN_MM of G)."""
        q1, q2 = float(x[0]), float(x[2])
        rho = math.hypot(q1, q2)
        if not RHO_MIN_MM < rho < math.inf:
            return np.zeros((0, 2))
        t = np.linspace(-half_length, half_length, n)
        return np.column_stack([q1 - t * q2 / rho, q2 + t * q1 / rho])

    def measure(self, x: FloatArray, arr: SensorArray) -> Measurement:
        """h (mV) and H (m, 5) at ``x``; ``u, w`` of the Measurement are the nearest point in
        each sensor's frame."""
        b = arr.beta
        q1, q2 = float(x[0]), float(x[2])
        with np.errstate(all="ignore"):
            p = plane_rows(q1, q2, float(x[4]), self.cos_max, arr.sx, arr.sy, arr.cos_a,
                           arr.sin_a, b[:, 0], b[:, 1], b[:, 2], b[:, 3])
            dx, dy = q1 - arr.sx, q2 - arr.sy
            u = arr.cos_a * dy - arr.sin_a * dx
            w = arr.cos_a * dx + arr.sin_a * dy
        return _measurement(arr, 5, {0: p.dq1, 2: p.dq2, 4: p.dlam}, p.h, p.valid, u, w,
                            p.theta, p.d)


@dataclass(frozen=True)
class Corner:
    """Two flat faces meeting at an edge, ``corner_angle_deg`` apart (a box: 90°), seen from
    above (:mod:`psn_daemon.model.corner`): ``(q1, q2)`` is the edge, the sixth state
    ``x[5] = psi`` (rad) the direction from the edge into the object. Out of model: a beam within
    ``edge_margin`` (mm) of the edge, incidence beyond ``theta_max_deg``, ``d + beta4 <= 0`` or
    ``cos(beta3 theta) <= 0``. ``psi0``, ``psi_sigma`` (rad) and ``psi_psd`` (rad²/s) are the
    orientation's start, prior σ and random walk."""

    corner_angle_deg: float = CORNER_ANGLE_DEG
    theta_max_deg: float = THETA_MAX_DEG
    edge_margin: float = EDGE_MARGIN_MM
    psi0: float = 0.5 * math.pi
    psi_sigma: float = math.radians(30.0)
    psi_psd: float = 0.01
    kind: ClassVar[str] = "corner"
    n_state: ClassVar[int] = 6
    state_names: ClassVar[tuple[str, ...]] = (*STATE5, "psi")
    h_cols: ClassVar[tuple[int, ...]] = (0, 2, 4, 5)

    @property
    def half_angle(self) -> float:
        return 0.5 * math.radians(self.corner_angle_deg)

    @property
    def cos_max(self) -> float:
        return math.cos(math.radians(self.theta_max_deg))

    @property
    def scalar_row(self) -> Callable[..., tuple[float, ...] | None]:
        return corner_row

    @property
    def scalar_consts(self) -> tuple[float, ...]:
        return (self.half_angle, self.cos_max, self.edge_margin)

    @property
    def x5_start(self) -> float:
        return self.psi0

    @property
    def x5_sigma(self) -> float:
        return self.psi_sigma

    @property
    def x5_psd(self) -> float:
        return self.psi_psd

    @property
    def x5_range(self) -> tuple[float, float]:
        return (-math.inf, math.inf)

    def shape(self, x: FloatArray) -> dict[str, float]:
        """``psi``: the direction into the object (rad from G's x-axis); ``corner_angle``
        (rad): the angle between the faces."""
        return {"psi": float(x[5]), "corner_angle": 2.0 * self.half_angle}

    def outline(self, x: FloatArray, n: int = 64, length: float = 60.0) -> FloatArray:
        """The two faces, ``length`` (mm) each from the edge, as one polyline of (n, 2)
        points in G through the edge."""
        q1, q2, psi = float(x[0]), float(x[2]), float(x[5])
        t = np.linspace(-length, length, n)
        ang = np.where(t < 0.0, psi - self.half_angle, psi + self.half_angle)
        return np.column_stack([q1 + np.abs(t) * np.cos(ang), q2 + np.abs(t) * np.sin(ang)])

    def measure(self, x: FloatArray, arr: SensorArray) -> Measurement:
        """h (mV) and H (m, 6) at ``x`` (``x[5]`` the orientation, rad)."""
        b = arr.beta
        q1, q2 = float(x[0]), float(x[2])
        with np.errstate(all="ignore"):
            c = corner_rows(q1, q2, float(x[4]), float(x[5]), self.half_angle, self.cos_max,
                            self.edge_margin, arr.sx, arr.sy, arr.cos_a, arr.sin_a, b[:, 0],
                            b[:, 1], b[:, 2], b[:, 3])
            dx, dy = q1 - arr.sx, q2 - arr.sy
            u = arr.cos_a * dy - arr.sin_a * dx
            w = arr.cos_a * dx + arr.sin_a * dy
        return _measurement(arr, 6, {0: c.dq1, 2: c.dq2, 4: c.dlam, 5: c.dpsi}, c.h, c.valid,
                            u, w, c.theta, c.d)


#: the model kinds a config's ``object.model`` may name
MODEL_KINDS: tuple[str, ...] = (Cylinder.kind, CylinderRadius.kind, Plane.kind, Corner.kind)


def object_model(obj: CylinderConfig | PsnConfig) -> Cylinder | CylinderRadius | Plane | Corner:
    """The model a config's ``object:`` section names (``cylinder`` when it names none)."""
    o = getattr(obj, "object", obj)
    kind = getattr(o, "model", Cylinder.kind)
    if kind == Cylinder.kind:
        return Cylinder(radius=o.radius)
    if kind == CylinderRadius.kind:
        return CylinderRadius(radius_range=o.radius_range, radius0=o.radius,
                              radius_sigma=o.radius_sigma, radius_psd=o.radius_psd,
                              theta_max_deg=o.theta_max_deg)
    if kind == Plane.kind:
        return Plane(theta_max_deg=o.theta_max_deg)
    if kind == Corner.kind:
        return Corner(corner_angle_deg=o.corner_angle_deg, theta_max_deg=o.theta_max_deg)
    raise ValueError(f"unknown object model {kind!r}; expected one of {MODEL_KINDS}")
