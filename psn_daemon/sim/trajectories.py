"""Object trajectories and reflectance profiles of the simulated world, as functions of time.

Everything here is pure maths (no I/O) and vectorised: ``t`` is a scalar or any numpy array of
times in s, and every output has ``t``'s shape. Positions are the object's reference point
``(q1, q2)`` (a cylinder's centre; for the other shapes see :mod:`psn_daemon.sim.objects`) in
the gripper frame G in mm, velocities in mm/s; the reflectance gain ``lambda`` is the
dimensionless gain of eq. (1) (1 for the white bond paper the sensors were calibrated on).

Before its first and after its last defined time a trajectory or profile holds its end value
with zero rate, so a world can be sampled a little past ``duration_s`` without surprises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import PchipInterpolator

FloatArray = NDArray[np.float64]
Interpolation = Literal["linear", "smooth"]


class Trajectory(Protocol):
    """A planar object path: ``state(t) -> (q1, q1_dot, q2, q2_dot)`` in mm and mm/s."""

    def state(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]: ...


class Reflectance(Protocol):
    """A reflectance profile: ``value(t) -> lambda`` (dimensionless, same shape as ``t``)."""

    def value(self, t: ArrayLike) -> FloatArray: ...


# -- 1-D interpolation with its derivative -------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Interp1:
    """Interpolant through keyframes ``(times, values)`` with an analytic time derivative.

    - ``linear``: piecewise linear; the derivative is the segment's slope (piecewise constant).
    - ``smooth``: monotone piecewise-cubic Hermite (PCHIP, scipy): C1, passes through every
      keyframe and never overshoots between them, so a path stays within its waypoints' hull
      (a C2 spline could swing the object out of the sensors' working range).
    A single keyframe gives a constant.
    """

    times: FloatArray
    values: FloatArray
    interpolation: Interpolation = "linear"
    _pchip: PchipInterpolator | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=float)
        v = np.asarray(self.values, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or t.size == 0:
            raise ValueError("keyframe times and values must be 1-D arrays of equal, non-zero length")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("keyframe times must be strictly increasing")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "values", v)
        if self.interpolation == "smooth" and t.size >= 2:
            object.__setattr__(self, "_pchip", PchipInterpolator(t, v, extrapolate=False))

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Value and time derivative at ``t`` (held constant outside the keyframes)."""
        t = np.asarray(t, dtype=float)
        tk, vk = self.times, self.values
        if tk.size == 1:
            return np.full(t.shape, vk[0]), np.zeros(t.shape)
        tc = np.clip(t, tk[0], tk[-1])
        inside = (t > tk[0]) & (t < tk[-1])
        if self._pchip is not None:
            val = np.asarray(self._pchip(tc), dtype=float)
            rate = np.asarray(self._pchip(tc, 1), dtype=float)
        else:
            val = np.interp(tc, tk, vk)
            seg = np.clip(np.searchsorted(tk, tc, side="right") - 1, 0, tk.size - 2)
            rate = (vk[seg + 1] - vk[seg]) / (tk[seg + 1] - tk[seg])
        return val, np.where(inside, rate, 0.0)


# -- trajectories ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stationary:
    """The object at rest at ``(q1, q2)`` mm (paper Sec. 4.1, 4.2)."""

    q1: float
    q2: float

    def state(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        shape = np.shape(t)
        zero = np.zeros(shape)
        return np.full(shape, self.q1), zero, np.full(shape, self.q2), zero.copy()


@dataclass(frozen=True)
class SinusoidApproach:
    """A straight approach with a superimposed sinusoid (paper Sec. 4.3).

    The centre of the oscillation moves at constant velocity from ``start`` (at t = 0) to
    ``end`` (at ``t_end``, then it stops); the object oscillates about it along ``axis`` (G's q1
    or q2) as ``amplitude * sin(2 pi frequency_hz t + phase)``. With start (0, 140), end (0, 50),
    axis q1, amplitude 8 mm and 0.5 Hz this is the paper's "towards the PSN along a sinusoidal
    trajectory with an amplitude of 8 mm and a frequency of 0.5 Hz".

    :param start, end: (q1, q2) mm.  :param t_end: s.  :param phase: rad.
    """

    start: tuple[float, float]
    end: tuple[float, float]
    t_end: float
    axis: Literal["q1", "q2"] = "q1"
    amplitude: float = 8.0
    frequency_hz: float = 0.5
    phase: float = 0.0

    def state(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        t = np.asarray(t, dtype=float)
        s = np.clip(t / self.t_end, 0.0, 1.0) if self.t_end > 0 else np.ones(t.shape)
        moving = (t > 0.0) & (t < self.t_end)
        c = [a + (b - a) * s for a, b in zip(self.start, self.end, strict=True)]
        cv = [np.where(moving, (b - a) / self.t_end, 0.0) if self.t_end > 0 else np.zeros(t.shape)
              for a, b in zip(self.start, self.end, strict=True)]
        om = 2.0 * math.pi * self.frequency_hz
        osc = self.amplitude * np.sin(om * t + self.phase)
        osc_v = self.amplitude * om * np.cos(om * t + self.phase)
        k = 0 if self.axis == "q1" else 1
        c[k] = c[k] + osc
        cv[k] = cv[k] + osc_v
        return c[0], cv[0], c[1], cv[1]


@dataclass(frozen=True, eq=False)
class Piecewise:
    """A path through timed waypoints, ``linear`` or ``smooth`` (PCHIP) per axis; see Interp1."""

    q1: Interp1
    q2: Interp1

    @classmethod
    def from_waypoints(cls, times: ArrayLike, q1: ArrayLike, q2: ArrayLike,
                       interpolation: Interpolation = "linear") -> Piecewise:
        tt = np.asarray(times, dtype=float)
        return cls(Interp1(tt, np.asarray(q1, float), interpolation),
                   Interp1(tt, np.asarray(q2, float), interpolation))

    def state(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        q1, v1 = self.q1(t)
        q2, v2 = self.q2(t)
        return q1, v1, q2, v2


@dataclass(frozen=True, eq=False)
class Polar:
    """A path through timed waypoints given by ``distance`` from G's origin (mm) and
    ``bearing`` (rad from G's y-axis, the palm's normal, towards +x), interpolated in those
    coordinates: ``q1 = rho sin(beta)``, ``q2 = rho cos(beta)``. A plate's nearest point at a
    fixed distance with a changing bearing is a plate turning in front of the palm."""

    rho: Interp1
    bearing: Interp1

    @classmethod
    def from_waypoints(cls, times: ArrayLike, distance: ArrayLike, bearing: ArrayLike,
                       interpolation: Interpolation = "linear") -> Polar:
        tt = np.asarray(times, dtype=float)
        return cls(Interp1(tt, np.asarray(distance, float), interpolation),
                   Interp1(tt, np.asarray(bearing, float), interpolation))

    def state(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        rho, rho_v = self.rho(t)
        b, b_v = self.bearing(t)
        sb, cb = np.sin(b), np.cos(b)
        return rho * sb, rho_v * sb + rho * cb * b_v, rho * cb, rho_v * cb - rho * sb * b_v


# -- reflectance profiles -----------------------------------------------------------------------


@dataclass(frozen=True)
class ConstantReflectance:
    """lambda constant (1 = the calibration's white bond paper, Sec. 2.2)."""

    lam: float = 1.0

    def value(self, t: ArrayLike) -> FloatArray:
        return np.full(np.shape(t), self.lam)


@dataclass(frozen=True)
class StepReflectance:
    """lambda = ``before`` until ``t_step``, then ``after`` (paper Sec. 4.2: the black band,
    lambda ≈ 0.2, slipped off at 10 s). ``rise_s`` > 0 spreads the change over a smoothstep of
    that length starting at ``t_step`` (a band pulled off by hand is not instantaneous)."""

    before: float
    after: float
    t_step: float
    rise_s: float = 0.0

    def value(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=float)
        if self.rise_s <= 0.0:
            s = (t >= self.t_step).astype(float)
        else:
            x = np.clip((t - self.t_step) / self.rise_s, 0.0, 1.0)
            s = x * x * (3.0 - 2.0 * x)
        return self.before + (self.after - self.before) * s


@dataclass(frozen=True, eq=False)
class KeyframeReflectance:
    """lambda through timed keyframes, ``linear`` or ``smooth`` (PCHIP); see Interp1."""

    interp: Interp1

    def value(self, t: ArrayLike) -> FloatArray:
        return self.interp(t)[0]
