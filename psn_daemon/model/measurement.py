"""The EKF's measurement function: eq. (4)'s h(x) for all sensors, with its Jacobian H.

State ``x = [q1, q1_dot, q2, q2_dot, lambda]`` (eq. (3)): object centre in the gripper frame G
(mm), its velocity (mm/s) and the reflectance gain (dimensionless). ``h`` is in mV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.model.geometry import sensor_frame, theta_d_partials
from psn_daemon.model.sensor import sensor_response_partials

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
    """h(x) and H at one state. Rows where ``valid`` is False are "out of model" (|u| >= r or
    d + beta4 <= 0) and hold zeros, never NaN or inf."""

    h: FloatArray        # (m,) mV
    H: FloatArray        # (m, 5)
    valid: BoolArray     # (m,)
    u: FloatArray        # (m,) mm, lateral offset in each sensor frame
    w: FloatArray        # (m,) mm, range along each line of sight
    theta: FloatArray    # (m,) rad, 0 where invalid
    d: FloatArray        # (m,) mm, 0 where invalid


def measure(x: FloatArray, arr: SensorArray) -> Measurement:
    """Evaluate eq. (4)'s h(x) (eqs. (1), (2) through ^Si T_G) and H = ∂h/∂x for every sensor.

    A sensor is *valid* ("in model") when eq. (2) is defined with a non-zero ``r cos(theta)``
    (``|u| < r`` strictly, so dtheta/du = 1 / (r cos theta) is finite), eq. (1) is defined
    (``d + beta4 > 0``) and h and H came out finite. Invalid rows are zero, so no NaN or inf is
    ever returned, whatever ``x`` is (including non-finite or astronomically large states).
    """
    q1, q2, lam = float(x[0]), float(x[2]), float(x[4])
    r = arr.radius
    b = arr.beta
    with np.errstate(all="ignore"):
        u, w = sensor_frame(q1, q2, arr.sx, arr.sy, arr.cos_a, arr.sin_a)
        valid = (np.abs(u) < r) & np.isfinite(w)
        # Evaluate only the in-domain sensors, so no NaN is ever formed.
        uu = np.where(valid, u, 0.0)
        ww = np.where(valid, w, r + 1.0)
        valid &= r * r - uu * uu > 0.0
        uu = np.where(valid, uu, 0.0)
        theta, d, dth_du, dd_du = theta_d_partials(uu, ww, r)
        valid &= d + b[:, 3] > 0.0
        d_safe = np.where(valid, d, 1.0 - b[:, 3])
        h, p = sensor_response_partials(d_safe, theta, lam, b[:, 0], b[:, 1], b[:, 2], b[:, 3])
        dh_du = p.theta * dth_du + p.d * dd_du
        dh_dw = p.d
        H = np.zeros((arr.m, 5))
        H[:, 0] = dh_du * -arr.sin_a + dh_dw * arr.cos_a
        H[:, 2] = dh_du * arr.cos_a + dh_dw * arr.sin_a
        H[:, 4] = p.lam
    valid &= np.isfinite(h) & np.isfinite(H).all(axis=1)
    h = np.where(valid, h, 0.0)
    H[~valid] = 0.0
    return Measurement(h=h, H=H, valid=valid, u=u, w=w,
                       theta=np.where(valid, theta, 0.0), d=np.where(valid, d, 0.0))
