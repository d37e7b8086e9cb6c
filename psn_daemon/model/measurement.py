"""The EKF's measurement function: eq. (4)'s h(x) for all sensors, with its Jacobian H.

State ``x = [q1, q1_dot, q2, q2_dot, lambda]`` (eq. (3)): object centre in the gripper frame G
(mm), its velocity (mm/s) and the reflectance gain (dimensionless). ``h`` is in mV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.model.cylinder import cylinder_rows

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class SensorArray:
    """The PSN's sensors as arrays of shape (m,), ready for vectorised evaluation."""

    names: tuple[str, ...]
    sx: FloatArray        # mm, sensor face centre in G
    sy: FloatArray        # mm
    cos_a: FloatArray     # line of sight direction in G
    sin_a: FloatArray
    beta: FloatArray      # (m, 4): beta1..beta4 of eq. (1)
    radius: float         # mm, cylinder radius

    @classmethod
    def from_config(cls, cfg: PsnConfig) -> SensorArray:
        s = cfg.sensors
        return cls(
            names=cfg.sensor_names,
            sx=np.array([e.x for e in s]),
            sy=np.array([e.y for e in s]),
            cos_a=np.cos([e.alpha for e in s]),
            sin_a=np.sin([e.alpha for e in s]),
            beta=np.array([e.beta for e in s], dtype=float),
            radius=cfg.object.radius,
        )

    @property
    def m(self) -> int:
        return len(self.names)


@dataclass(frozen=True, eq=False)
class Measurement:
    """h(x) and H at one state. Rows where ``valid`` is False are "out of model" (for the
    cylinder |u| >= r, d + beta4 <= 0 or cos(beta3 theta) <= 0; each model of
    :mod:`psn_daemon.model.objects` states its domain) and hold zeros, never NaN or inf."""

    h: FloatArray        # (m,) mV
    H: FloatArray        # (m, n_state): 5, or 6 with the radius state
    valid: BoolArray     # (m,)
    u: FloatArray        # (m,) mm, lateral offset in each sensor frame
    w: FloatArray        # (m,) mm, range along each line of sight
    theta: FloatArray    # (m,) rad, 0 where invalid
    d: FloatArray        # (m,) mm, 0 where invalid


def measure(x: FloatArray, arr: SensorArray) -> Measurement:
    """Evaluate eq. (4)'s h(x) (eqs. (1), (2) through ^Si T_G) and H = ∂h/∂x for every sensor.

    A sensor is *valid* ("in model") when eq. (2) is defined with a non-zero ``r cos(theta)``
    (``|u| < r`` strictly, so dtheta/du = 1 / (r cos theta) is finite), eq. (1) is defined
    (``d + beta4 > 0`` and ``cos(beta3 theta) > 0``) and h and H came out finite. Invalid rows are
    zero, so no NaN or inf is ever returned, whatever ``x`` is (including non-finite or
    astronomically large states).
    """
    q1, q2, lam = float(x[0]), float(x[2]), float(x[4])
    b = arr.beta
    with np.errstate(all="ignore"):
        c = cylinder_rows(q1, q2, lam, arr.radius, arr.sx, arr.sy, arr.cos_a, arr.sin_a,
                          b[:, 0], b[:, 1], b[:, 2], b[:, 3])
    H = np.zeros((arr.m, 5))
    H[:, 0] = c.dq1
    H[:, 2] = c.dq2
    H[:, 4] = c.dlam
    return Measurement(h=c.h, H=H, valid=c.valid, u=c.u, w=c.w, theta=c.theta, d=c.d)
