"""Eq. (4)'s h(x) and H for a flat surface: a line in the gripper plane, per sensor.

The state keeps the filter's layout ``[q1, q1_dot, q2, q2_dot, lambda]`` of eq. (3), with
``q = (q1, q2)`` the surface's nearest point to the palm origin G (mm): its distance
``rho = |q|``, orientation ``phi = atan2(q2, q1)`` and unit normal ``n = q / rho`` (pointing
away from the palm). The surface is the line ``{p : n·p = rho}``. A sensor with its face at
``s`` and line of sight ``a = (cos alpha, sin alpha)`` meets it at

    d = (rho - n·s) / (n·a),    theta = alpha - phi  (so cos theta = n·a),

``d`` along the line of sight (mm) and ``theta`` the angle between the line of sight and the
surface normal (rad, signed: eq. (1) is even in theta, and the signed angle is smooth where the
beam meets the surface head-on). Partials, with ``n' = (-sin phi, cos phi)``:

    ∂d/∂rho = 1 / cos theta,    ∂d/∂phi = (-s·n' - d sin theta) / cos theta,    ∂theta/∂phi = -1,

and ``∂rho/∂q = n``, ``∂phi/∂q = n' / rho``.

Domain (a sensor outside it is out of model): ``n·a > cos(theta_max)``, the surface faces the
sensor within the angle where eq. (1)'s angle law holds (``theta_max`` 65° by default: the
paper's calibration shows significant errors beyond ±65°, Sec. 2.2); ``d + beta4 > 0`` and
``cos(beta3 theta) > 0`` (eq. (1) is defined, :mod:`psn_daemon.model.sensor`; the second matters
where ``theta_max`` reaches ``90° / beta3``); ``rho > RHO_MIN_MM`` (the orientation is undefined
for a surface through G, which lies on the palm: no object is there).

As for the cylinder (:mod:`psn_daemon.model.cylinder`), two forms: :func:`plane_rows`
(vectorised, the reference and the numpy path) and :func:`plane_row` (Python floats, the scalar
filter), tested against each other.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from psn_daemon.model.sensor import response_state_partials

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_INF = math.inf
#: below this distance from G (mm) the surface's orientation is undefined: out of model
RHO_MIN_MM = 1.0
#: default largest incidence angle of the model's domain, deg (eq. (1)'s angle law, Sec. 2.2)
THETA_MAX_DEG = 65.0


class PlaneRows(NamedTuple):
    """h and its partials for every sensor (m,), zero where ``valid`` is False; ``theta``
    (rad) and ``d`` (mm) of each line of sight's hit, 0 where invalid."""

    h: FloatArray        # mV
    dq1: FloatArray      # ∂h/∂q1, mV/mm
    dq2: FloatArray      # ∂h/∂q2, mV/mm
    dlam: FloatArray     # ∂h/∂lambda, mV
    valid: BoolArray
    theta: FloatArray
    d: FloatArray


class PlaneGeometry(NamedTuple):
    """Per sensor (m,): ``theta`` (rad), ``d`` (mm) and their partials in ``(q1, q2)``, and
    where the sensor is in the model's domain (rows outside hold harmless numbers)."""

    theta: FloatArray
    d: FloatArray
    dth_dq1: FloatArray
    dth_dq2: FloatArray
    dd_dq1: FloatArray
    dd_dq2: FloatArray
    valid: BoolArray


def plane_geometry(q1: float, q2: float, sx: FloatArray, sy: FloatArray, ca: FloatArray,
                   sa: FloatArray, cos_max: float) -> PlaneGeometry:
    """Where each line of sight meets the line with nearest point ``(q1, q2)`` to G (mm), with
    the partials (module docstring). ``cos_max = cos(theta_max)``. Rows outside the geometric
    domain (``n·a <= cos_max``, ``rho <= RHO_MIN_MM``, non-finite) are computed from safe
    stand-ins and flagged invalid; ``d + beta4 > 0`` is the caller's (it needs eq. (1))."""
    rho = math.hypot(q1, q2)
    ok = RHO_MIN_MM < rho < _INF
    r = rho if ok else 1.0
    n1, n2 = (q1 / r, q2 / r) if ok else (1.0, 0.0)
    c = n1 * ca + n2 * sa                     # cos theta = n·a
    valid = (c > cos_max) & ok
    c = np.where(valid, c, 1.0)
    sn = n1 * sa - n2 * ca                    # sin theta, theta = alpha - phi
    d = (r - (n1 * sx + n2 * sy)) / c
    dd_drho = 1.0 / c
    dd_dphi = ((sx * n2 - sy * n1) - d * sn) / c
    theta = np.arctan2(sn, c)
    # ∂rho/∂q = n, ∂phi/∂q = (-n2, n1) / rho, ∂theta/∂phi = -1
    return PlaneGeometry(theta=theta, d=d, dth_dq1=np.broadcast_to(n2 / r, c.shape),
                         dth_dq2=np.broadcast_to(-n1 / r, c.shape),
                         dd_dq1=dd_drho * n1 - dd_dphi * (n2 / r),
                         dd_dq2=dd_drho * n2 + dd_dphi * (n1 / r),
                         valid=valid & np.isfinite(d))


def plane_rows(q1: float, q2: float, lam: float, cos_max: float, sx: FloatArray,
               sy: FloatArray, ca: FloatArray, sa: FloatArray, b1: FloatArray, b2: FloatArray,
               b3: FloatArray, b4: FloatArray) -> PlaneRows:
    """Eq. (1) of the surface with nearest point ``(q1, q2)`` (mm) and reflectance ``lam``
    for all sensors, with the partials of h: :func:`plane_geometry` chained with
    :func:`~psn_daemon.model.sensor.response_state_partials`. No NaN or inf is returned; call
    under ``np.errstate(all="ignore")`` where the inputs may overflow."""
    g = plane_geometry(q1, q2, sx, sy, ca, sa, cos_max)
    valid = g.valid & (g.d + b4 > 0.0)
    h, p_d, p_th, p_lam, cos_bt = response_state_partials(np.where(valid, g.d, 1.0 - b4),
                                                          g.theta, lam, b1, b2, b3, b4)
    valid &= cos_bt > 0.0                # eq. (1)'s angular domain (model.sensor)
    dq1 = p_th * g.dth_dq1 + p_d * g.dd_dq1
    dq2 = p_th * g.dth_dq2 + p_d * g.dd_dq2
    valid &= np.isfinite(h + dq1 + dq2 + p_lam)
    z = 0.0
    return PlaneRows(h=np.where(valid, h, z), dq1=np.where(valid, dq1, z),
                     dq2=np.where(valid, dq2, z), dlam=np.where(valid, p_lam, z), valid=valid,
                     theta=np.where(valid, g.theta, z), d=np.where(valid, g.d, z))


def plane_row(X0: float, X2: float, X4: float, sx: float, sy: float, ca: float, sa: float,
              b1: float, b2: float, b3: float, b4: float, cos_max: float,
              _unused: float = 0.0) -> tuple[float, float, float, float] | None:
    """One sensor's h (mV) and ``∂h/∂q1, ∂h/∂q2, ∂h/∂lambda`` for the surface with nearest
    point ``(X0, X2)`` (mm) and reflectance ``X4``: the scalar form of :func:`plane_rows` in
    Python floats (the same signature as :func:`~psn_daemon.model.cylinder.cylinder_row`, its
    two model constants being ``cos(theta_max)`` and an unused 0). None out of the domain."""
    rho = math.hypot(X0, X2)
    if not RHO_MIN_MM < rho < _INF:
        return None
    n1 = X0 / rho
    n2 = X2 / rho
    c = n1 * ca + n2 * sa
    if not c > cos_max:
        return None
    sn = n1 * sa - n2 * ca
    d = (rho - (n1 * sx + n2 * sy)) / c
    base = d + b4
    if not base > 0.0:
        return None
    try:
        g = b1 * base ** (-b2)
    except OverflowError:
        return None
    bt = b3 * math.atan2(sn, c)
    cb = math.cos(bt)
    if not cb > 0.0:                   # eq. (1)'s angular domain (model.sensor)
        return None
    hh = X4 * g * cb
    dh_dd = -b2 * hh / base
    dh_dth = -X4 * g * b3 * math.sin(bt)
    dd_dphi = ((sx * n2 - sy * n1) - d * sn) / c
    dh_drho = dh_dd / c
    dh_dphi = dh_dd * dd_dphi - dh_dth
    H0 = dh_drho * n1 - dh_dphi * (n2 / rho)
    H2 = dh_drho * n2 + dh_dphi * (n1 / rho)
    H4 = g * cb
    if not abs(hh) + abs(H0) + abs(H2) + abs(H4) < _INF:
        return None
    return (hh, H0, H2, H4)
