"""Eq. (4)'s h(x) and H for a corner: two flat faces meeting at an edge (a box seen from above).

State ``[q1, q1_dot, q2, q2_dot, lambda, psi]``: ``c = (q1, q2)`` is the edge (the apex in the
gripper plane, mm), ``psi`` (rad, from G's x-axis) the direction from the apex into the
object, along the bisector of its faces (``psi = pi/2``: the edge points at the palm). With
``beta`` half the angle between the faces (45° for a box), the faces leave the apex along
``psi ± beta``, and their outward normals are ``n_k = (cos g_k, sin g_k)`` with
``g_1 = psi + beta + pi/2``, ``g_2 = psi - beta - pi/2``. The object is the wedge
``{p : n_1·(p - c) <= 0 and n_2·(p - c) <= 0}``.

A sensor at ``s`` with line of sight ``a`` enters the wedge through the face it meets last of
those it approaches (``n_k·a < 0``, the entry of a convex body); through face k,

    d = n_k·(c - s) / (n_k·a),    theta = alpha - g_k - pi   (cos theta = -n_k·a),

and with ``n_k' = (-sin g_k, cos g_k)``:

    ∂d/∂c = n_k / (n_k·a),   ∂d/∂psi = (n_k'·(c - s) - d n_k'·a) / (n_k·a),   ∂theta/∂psi = -1.

Domain (else out of model): the beam meets a face (not the apex's other side) at least
``edge_margin`` (mm) from the edge, where the spot does not straddle it and h is smooth;
incidence within ``theta_max`` (eq. (1)'s angle law, as for :mod:`psn_daemon.model.plane`);
``d + beta4 > 0`` and ``cos(beta3 theta) > 0`` (eq. (1)'s domain, :mod:`psn_daemon.model.sensor`).
Two forms, tested against each other: :func:`corner_rows` (numpy) and :func:`corner_row` (Python
floats, the scalar filter's, with the 6-state signature).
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
#: default angle between the faces, deg (a box)
CORNER_ANGLE_DEG = 90.0
#: default least distance of a beam's hit from the edge, mm
EDGE_MARGIN_MM = 3.0


class CornerRows(NamedTuple):
    """h and its partials for every sensor (m,), zero where ``valid`` is False; ``theta``
    (rad), ``d`` (mm) and ``face`` (1 or 2; 0 where invalid) of each beam's hit."""

    h: FloatArray
    dq1: FloatArray
    dq2: FloatArray
    dlam: FloatArray
    dpsi: FloatArray
    valid: BoolArray
    theta: FloatArray
    d: FloatArray
    face: NDArray[np.int8]


def corner_rows(q1: float, q2: float, lam: float, psi: float, half_angle: float,
                cos_max: float, margin: float, sx: FloatArray, sy: FloatArray,
                ca: FloatArray, sa: FloatArray, b1: FloatArray, b2: FloatArray,
                b3: FloatArray, b4: FloatArray) -> CornerRows:
    """Eq. (1) of the corner (module docstring) for all sensors, with the partials of h in
    q1, q2, lambda and psi. ``half_angle`` is beta (rad), ``cos_max = cos(theta_max)``,
    ``margin`` the edge margin (mm). No NaN or inf is returned; call under
    ``np.errstate(all="ignore")`` where the inputs may overflow."""
    m = sx.shape[0]
    best_t = np.full(m, -_INF)
    face = np.zeros(m, dtype=np.int8)
    g_of = (psi + half_angle + 0.5 * math.pi, psi - half_angle - 0.5 * math.pi)
    ok_state = all(math.isfinite(v) for v in (q1, q2, psi))
    cx, cy = (q1, q2) if ok_state else (0.0, 0.0)
    ns = [(math.cos(g), math.sin(g)) if ok_state else (1.0, 0.0) for g in g_of]
    dn_a = []
    for k, (nx, ny) in enumerate(ns):
        na = nx * ca + ny * sa
        dn_a.append(na)
        t = (nx * (cx - sx) + ny * (cy - sy)) / np.where(na < 0.0, na, -1.0)
        take = (na < 0.0) & (t > best_t)
        best_t = np.where(take, t, best_t)
        face = np.where(take, np.int8(k + 1), face)
    valid = (face > 0) & np.isfinite(best_t) & ok_state
    # the hit must lie on the face, not on its line beyond the edge: inside the other face's
    # half-plane by the margin (distance along the face from the edge = that / sin(2 beta))
    px = sx + best_t * ca
    py = sy + best_t * sa
    k2 = face == 2
    nox = np.where(k2, ns[0][0], ns[1][0])
    noy = np.where(k2, ns[0][1], ns[1][1])
    inside = -(nox * (px - cx) + noy * (py - cy))
    valid &= inside >= margin * math.sin(2.0 * half_angle)
    nx = np.where(k2, ns[1][0], ns[0][0])
    ny = np.where(k2, ns[1][1], ns[0][1])
    na = np.where(k2, dn_a[1], dn_a[0])
    c = -na                                   # cos theta
    valid &= c > cos_max
    na_s = np.where(valid, na, -1.0)
    d = np.where(valid, best_t, 1.0)
    sn = ca * ny - sa * nx                    # sin theta, theta = alpha - g - pi
    theta = np.arctan2(sn, c)
    valid &= d + b4 > 0.0
    h, p_d, p_th, p_lam, cos_bt = response_state_partials(np.where(valid, d, 1.0 - b4),
                                                          theta, lam, b1, b2, b3, b4)
    valid &= cos_bt > 0.0                # eq. (1)'s angular domain (model.sensor)
    # n' = (-ny, nx); dd/dpsi = (n'·(c - s) - d n'·a) / (n·a); dtheta/dpsi = -1
    dd_dpsi = ((-ny * (cx - sx) + nx * (cy - sy)) - d * (-ny * ca + nx * sa)) / na_s
    dq1 = p_d * (nx / na_s)
    dq2 = p_d * (ny / na_s)
    dpsi = p_d * dd_dpsi - p_th
    valid &= np.isfinite(h + dq1 + dq2 + p_lam + dpsi)
    z = 0.0
    return CornerRows(h=np.where(valid, h, z), dq1=np.where(valid, dq1, z),
                      dq2=np.where(valid, dq2, z), dlam=np.where(valid, p_lam, z),
                      dpsi=np.where(valid, dpsi, z), valid=valid,
                      theta=np.where(valid, theta, z), d=np.where(valid, d, z),
                      face=np.where(valid, face, np.int8(0)).astype(np.int8))


def corner_row(X0: float, X2: float, X4: float, X5: float, sx: float, sy: float, ca: float,
               sa: float, b1: float, b2: float, b3: float, b4: float, half_angle: float,
               cos_max: float, margin: float
               ) -> tuple[float, float, float, float, float] | None:
    """One sensor's h (mV) and ``∂h/∂q1, ∂h/∂q2, ∂h/∂lambda, ∂h/∂psi`` for the corner with
    edge ``(X0, X2)`` (mm), reflectance ``X4`` and orientation ``psi = X5`` (rad): the scalar
    form of :func:`corner_rows`. None out of the domain."""
    if not (-_INF < X0 < _INF and -_INF < X2 < _INF and -_INF < X5 < _INF):
        return None
    g1 = X5 + half_angle + 0.5 * math.pi
    g2 = X5 - half_angle - 0.5 * math.pi
    n1x, n1y, n2x, n2y = math.cos(g1), math.sin(g1), math.cos(g2), math.sin(g2)
    na1 = n1x * ca + n1y * sa
    na2 = n2x * ca + n2y * sa
    # entry of the convex wedge: the later of the faces the beam approaches (face 1 on a tie)
    t1 = (n1x * (X0 - sx) + n1y * (X2 - sy)) / na1 if na1 < 0.0 else -_INF
    t2 = (n2x * (X0 - sx) + n2y * (X2 - sy)) / na2 if na2 < 0.0 else -_INF
    if t1 >= t2:
        best, nx, ny, na, ox, oy = t1, n1x, n1y, na1, n2x, n2y
    else:
        best, nx, ny, na, ox, oy = t2, n2x, n2y, na2, n1x, n1y
    if not -_INF < best < _INF:
        return None
    d = best
    px = sx + d * ca
    py = sy + d * sa
    if not -(ox * (px - X0) + oy * (py - X2)) >= margin * math.sin(2.0 * half_angle):
        return None
    c = -na
    if not c > cos_max:
        return None
    base = d + b4
    if not base > 0.0:
        return None
    try:
        g_ = b1 * base ** (-b2)
    except OverflowError:
        return None
    bt = b3 * math.atan2(ca * ny - sa * nx, c)
    cb = math.cos(bt)
    if not cb > 0.0:                   # eq. (1)'s angular domain (model.sensor)
        return None
    hh = X4 * g_ * cb
    dh_dd = -b2 * hh / base
    dh_dth = -X4 * g_ * b3 * math.sin(bt)
    dd_dpsi = ((-ny * (X0 - sx) + nx * (X2 - sy)) - d * (-ny * ca + nx * sa)) / na
    H0 = dh_dd * (nx / na)
    H2 = dh_dd * (ny / na)
    H4 = g_ * cb
    H5 = dh_dd * dd_dpsi - dh_dth
    if not abs(hh) + abs(H0) + abs(H2) + abs(H4) + abs(H5) < _INF:
        return None
    return (hh, H0, H2, H4, H5)
