"""Eq. (4)'s h(x) and H for a cylinder: eq. (1) of the surface seen through eq. (2), per sensor.

One model in two forms that compute the same numbers:

- :func:`cylinder_rows`, vectorised over the sensors (numpy): the frame transform
  (:func:`~psn_daemon.model.geometry.sensor_frame`), eq. (2) with its partials
  (:func:`~psn_daemon.model.geometry.theta_d_partials`) and eq. (1) with its partials
  (:func:`~psn_daemon.model.sensor.response_state_partials`), chained. The reference
  :func:`~psn_daemon.model.measurement.measure` and the filter's numpy path use it.
- :func:`cylinder_row`, one sensor in Python floats and :mod:`math` (the scalar filter's hot
  loop, where a numpy call costs more than the arithmetic): the same chain written out, tested
  against :func:`cylinder_rows` intermediate by intermediate (tests/test_object_models.py).

The radius enters both as an argument, so the estimated-radius model
(:mod:`psn_daemon.model.objects`) uses them too, with ``∂h/∂r`` from the same partials.

Domain (a sensor outside it is out of model): the line of sight meets the circle, ``|u| < r``;
eq. (1) is defined there, ``d + beta4 > 0`` and ``cos(beta3 theta) > 0``
(:mod:`psn_daemon.model.sensor`); and, where a largest incidence ``theta_max`` is given (as
``sin_max = sin(theta_max)``), ``|theta| < theta_max``, i.e. ``|u| < r sin(theta_max)`` by
eq. (2): beyond about ±65° eq. (1)'s angle law no longer holds (the paper's calibration,
Sec. 2.2, Fig. 2), as for the flat surface (:mod:`psn_daemon.model.plane`). The estimated-radius
model uses it (sensors at the side of the object see it at grazing incidence); the paper's
fixed cylinder keeps ``sin_max = 1``, the circle's own limit.
Units: mm, rad, mV; the state's position ``(q1, q2)`` is the centre in G.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from psn_daemon.model.geometry import sensor_frame, theta_d_partials
from psn_daemon.model.sensor import response_state_partials

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_INF = math.inf


class CylinderRows(NamedTuple):
    """h and its partials for every sensor (m,), zero where ``valid`` is False (out of model:
    ``|u| >= r sin_max``, ``d + beta4 <= 0`` or anything non-finite). ``u, w`` (mm) are the centre in
    each sensor's frame (as computed, also where invalid); ``theta`` (rad) and ``d`` (mm) of
    eq. (2) are 0 where invalid. Also out of model: ``cos(beta3 theta) <= 0``, outside eq. (1)'s
    domain (:mod:`psn_daemon.model.sensor`; for ``beta3 > 1`` it is reached before ``|u| = r``,
    which keeps ``dtheta/du`` bounded)."""

    h: FloatArray        # mV
    dq1: FloatArray      # ∂h/∂q1, mV/mm
    dq2: FloatArray      # ∂h/∂q2, mV/mm
    dlam: FloatArray     # ∂h/∂lambda, mV
    dr: FloatArray | None  # ∂h/∂r, mV/mm (the radius as a state; only when asked for)
    valid: BoolArray
    u: FloatArray
    w: FloatArray
    theta: FloatArray
    d: FloatArray


def cylinder_rows(q1: float, q2: float, lam: float, r: float, sx: FloatArray, sy: FloatArray,
                  ca: FloatArray, sa: FloatArray, b1: FloatArray, b2: FloatArray,
                  b3: FloatArray, b4: FloatArray, radius_partial: bool = False,
                  sin_max: float = 1.0) -> CylinderRows:
    """Eqs. (1), (2) through ^Si T_G for all sensors at the centre ``(q1, q2)`` (mm),
    reflectance ``lam`` and radius ``r`` (mm), with the partials of h (``∂h/∂r`` too with
    ``radius_partial``).

    ``(sx, sy)`` are the sensor faces in G (mm), ``(ca, sa)`` their lines of sight, ``b1..b4``
    eq. (1)'s calibration, all (m,); ``sin_max`` is ``sin(theta_max)`` of the domain (module
    docstring; 1: no limit beyond the circle's). The position may also be arrays broadcasting
    against the sensors' (cells, 1), as the acquisition grid evaluates it. Out-of-model rows
    are masked before they are evaluated, so no NaN is ever formed or returned, whatever the
    inputs (non-finite ones included). Needs ``np.errstate(all="ignore")`` around it where
    the inputs may overflow (the callers hold it).
    """
    u, w = sensor_frame(q1, q2, sx, sy, ca, sa)
    valid = (np.abs(u) < r * sin_max) & (r * r - u * u > 0.0) & np.isfinite(w)
    # Evaluate only the in-domain sensors, so no NaN is ever formed (the masks are skipped
    # where every sensor is in: the common case, and the numpy path's hot loop).
    if valid.all():
        uu = u
        theta, d, dth_du, dd_du = theta_d_partials(u, w, r)
    else:
        uu = np.where(valid, u, 0.0)
        theta, d, dth_du, dd_du = theta_d_partials(uu, np.where(valid, w, r + 1.0), r)
    valid &= d + b4 > 0.0
    h, p_d, p_th, p_lam, cos_bt = response_state_partials(
        d if valid.all() else np.where(valid, d, 1.0 - b4), theta, lam, b1, b2, b3, b4)
    valid &= cos_bt > 0.0                # eq. (1)'s angular domain (model.sensor)
    dh_du = p_th * dth_du + p_d * dd_du
    dq1 = dh_du * -sa + p_d * ca
    dq2 = dh_du * ca + p_d * sa
    valid &= np.isfinite(h + dq1 + dq2 + p_lam)
    dr = None
    if radius_partial:
        # eq. (2) in r: dtheta/dr = -u / (r root) = -(u / r) dtheta/du, dd/dr = -r / root
        dr = -(p_th * (uu / r) + p_d * r) * dth_du
        valid &= np.isfinite(dr)
    out = CylinderRows(h=h, dq1=dq1, dq2=dq2, dlam=p_lam, dr=dr, valid=valid, u=u, w=w,
                       theta=theta, d=d)
    if not valid.all():
        bad = ~valid
        for a in out[:5] + out[8:]:
            if a is not None:
                a[bad] = 0.0
    return out


def cylinder_row(X0: float, X2: float, X4: float, sx: float, sy: float, ca: float, sa: float,
                 b1: float, b2: float, b3: float, b4: float, r: float,
                 rr: float) -> tuple[float, float, float, float] | None:
    """One sensor's h (mV) and its non-zero partials ``∂h/∂q1, ∂h/∂q2, ∂h/∂lambda`` at the state
    ``(q1, q2, lambda) = (X0, X2, X4)`` for a cylinder of radius ``r`` (``rr = r²``): eqs. (1)
    and (2) through ^Si T_G in Python floats, the scalar form of :func:`cylinder_rows`.

    :returns: None where the sensor is out of the model's domain (|u| >= r, d + beta4 <= 0,
        cos(beta3 theta) <= 0) or any value is not finite.
    """
    dx = X0 - sx
    dy = X2 - sy
    u = -sa * dx + ca * dy
    w = ca * dx + sa * dy
    if not (-r < u < r and -_INF < w < _INF):
        return None
    root2 = rr - u * u
    if not root2 > 0.0:
        return None
    root = math.sqrt(root2)
    base = w - root + b4
    if not base > 0.0:
        return None
    try:
        g = b1 * base ** (-b2)
    except OverflowError:              # Python's pow raises where numpy gives inf
        return None
    bt = b3 * math.asin(u / r)
    c = math.cos(bt)
    if not c > 0.0:                    # eq. (1)'s angular domain (model.sensor)
        return None
    hh = X4 * g * c
    dh_dd = -b2 * hh / base
    dh_du = (-X4 * g * b3 * math.sin(bt)) * (1.0 / root) + dh_dd * (u / root)
    H0 = dh_du * -sa + dh_dd * ca
    H2 = dh_du * ca + dh_dd * sa
    H4 = g * c
    if not abs(hh) + abs(H0) + abs(H2) + abs(H4) < _INF:
        return None
    return (hh, H0, H2, H4)


def cylinder_row_r(X0: float, X2: float, X4: float, X5: float, sx: float, sy: float,
                   ca: float, sa: float, b1: float, b2: float, b3: float, b4: float,
                   sin_max: float = 1.0, _k1: float = 0.0, _k2: float = 0.0
                   ) -> tuple[float, float, float, float, float] | None:
    """:func:`cylinder_row` with the radius as a state ``r = X5`` (mm): h and ``∂h/∂q1, ∂h/∂q2,
    ∂h/∂lambda, ∂h/∂r``. Eq. (2) in r: ``∂theta/∂r = -u / (r sqrt(r² - u²))``,
    ``∂d/∂r = -r / sqrt(r² - u²)``. None out of the domain (also ``r <= 0``, and
    ``|u| >= r sin_max``: ``sin_max = sin(theta_max)``, module docstring). The two trailing
    constants are unused (the 6-state signature the filters call)."""
    r = X5
    if not r > 0.0:
        return None
    dx = X0 - sx
    dy = X2 - sy
    u = -sa * dx + ca * dy
    w = ca * dx + sa * dy
    umax = r * sin_max
    if not (-umax < u < umax and -_INF < w < _INF):
        return None
    root2 = r * r - u * u
    if not root2 > 0.0:
        return None
    root = math.sqrt(root2)
    base = w - root + b4
    if not base > 0.0:
        return None
    try:
        g = b1 * base ** (-b2)
    except OverflowError:
        return None
    bt = b3 * math.asin(u / r)
    c = math.cos(bt)
    if not c > 0.0:                    # eq. (1)'s angular domain (model.sensor)
        return None
    hh = X4 * g * c
    dh_dd = -b2 * hh / base
    dh_dth = -X4 * g * b3 * math.sin(bt)
    inv = 1.0 / root
    dh_du = dh_dth * inv + dh_dd * (u / root)
    H0 = dh_du * -sa + dh_dd * ca
    H2 = dh_du * ca + dh_dd * sa
    H4 = g * c
    H5 = -(dh_dth * (u / r) + dh_dd * r) * inv
    if not abs(hh) + abs(H0) + abs(H2) + abs(H4) + abs(H5) < _INF:
        return None
    return (hh, H0, H2, H4, H5)
