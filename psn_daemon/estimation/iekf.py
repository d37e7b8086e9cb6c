"""The iterated measurement update (IEKF, Bell & Cathey 1993), shared by all three EKF paths.

The paper's update, eq. (5), is one Gauss–Newton step on the MAP cost of prior and
measurements,

    J(x) = (x - x_p)^T P_p^-1 (x - x_p) + (y - h(x))^T R^-1 (y - h(x)),

linearised at the prior ``x_p``. When ``H P H^T >> R`` (a large, honest P0) that step is nearly
the full Gauss–Newton step, and with h ~ 1/d² (eq. (1)) it can jump from 20 mm off straight out
of the model's domain (|u| >= r for every sensor), where the filter then stays lost.

:func:`iterated_update` iterates instead: at iterate ``x_i`` (``x_0 = x_p``), with ``h_i, H_i``
of eq. (4) evaluated there,

    K_i = P_p H_i^T (H_i P_p H_i^T + R)^-1,
    x_gn = x_p + K_i (y - h_i - H_i (x_p - x_i))          (Bell & Cathey's eq. for x_{i+1}),

and takes ``x_{i+1} = x_i + alpha (x_gn - x_i)`` with ``alpha = 1, 1/2, 1/4, ...``: the first
alpha at which every used sensor is still in the model's domain and ``J`` did not increase.
The first step (from ``x_0 = x_p``, the plain EKF's step of eq. (5) at ``alpha = 1``) is
always tried, however small; after it, the iteration stops when the Gauss–Newton step from
``x_i`` would move the position (q1, q2) by less than ``tol_mm`` (``x_i`` is then the estimate;
the sub-tolerance step is not taken), when no alpha is left above that tolerance, or after
``iterations`` linearisations. The first step with ``alpha = 1`` is the plain EKF's ``x``.
The covariance is the Joseph form of eq. (5) with the gain of the last linearisation point
``x_j`` (Bell & Cathey): ``P = (I - K_j H_j) P_p (I - K_j H_j)^T + K_j R K_j^T``. On
convergence ``x_j`` is the estimate itself; with one linearisation this is exactly eq. (5).

Callers pass the sensors already chosen at the prior (with a sample, in model, in gate); the
set stays fixed over the iterations. ``iterations == 1`` is never routed here: the paths keep
their plain eq. (5) code, so that setting is the paper's filter bit for bit. With more, every
path first runs that plain code and calls :func:`iterated_update` (from the prior again) only
when the plain step moves (q1, q2) by at least ``filter.update.iterate_above_mm``
(:func:`wants_iteration`): in steady state, where the step is a few µm, the iterated filter
costs what the plain one does and gives its result bit for bit.
Units: mm, mm/s, dimensionless lambda; signals mV, R mV².
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: ``meas(x) -> (h, H)`` over the used sensors at state ``x`` (shape (n,), n = 5, or 6 with the
#: radius state): h (k,) mV, H (k, n);
#: None when any of them is outside the model's domain there.
MeasureFn = Callable[[FloatArray], "tuple[FloatArray, FloatArray] | None"]


def wants_iteration(dq1: float, dq2: float, iterate_above_mm: float) -> bool:
    """Whether a plain update step that moved the position by ``(dq1, dq2)`` (mm) is to be
    iterated: at least ``iterate_above_mm`` long (a non-finite step is not: the caller's guard
    rejects the update, as the iterated update's would)."""
    return math.hypot(dq1, dq2) >= iterate_above_mm


def iterated_update(x_p: FloatArray, P_p: FloatArray, y: FloatArray, r: FloatArray,
                    h0: FloatArray, H0: FloatArray, meas: MeasureFn, iterations: int,
                    tol_mm: float) -> tuple[FloatArray, FloatArray, float, int]:
    """IEKF update of the prior ``(x_p, P_p)`` with the used sensors' signals ``y`` (mV).

    :param r: their measurement variances (the diagonal of R), mV².
    :param h0, H0: h and H (k, 5) at ``x_p`` (already computed by the caller).
    :param meas: h and H at another state (see :data:`MeasureFn`).
    :param iterations: the most Gauss–Newton steps (>= 1).
    :param tol_mm: after the first step, stop when a step moves (q1, q2) by less than this, mm.
    :returns: ``(x, P, nis, n_iterations)``; ``nis`` is ``nu^T S^-1 nu`` at the prior, as in the
        plain EKF. Any of them may be non-finite (the caller's guard rejects such an update).
    :raises numpy.linalg.LinAlgError: when S or P_p is singular.
    """
    n_x = len(x_p)
    Pinv = np.linalg.inv(P_p)
    rinv = 1.0 / r
    nu0 = y - h0
    x = x_p
    h, H = h0, H0
    e = y - h
    J = float(e @ (rinv * e))           # the prior term is 0 at x_p
    nis = math.nan
    n = 0
    while True:
        # Gauss-Newton step linearised at x (Bell & Cathey): K at x, then x_gn.
        PHt = P_p @ H.T
        S = H @ PHt
        S = 0.5 * (S + S.T)
        S.flat[:: S.shape[0] + 1] += r
        if n == 0:
            sol = np.linalg.solve(S, np.column_stack((PHt.T, nu0)))
            nis = float(nu0 @ sol[:, n_x])
            K = sol[:, :n_x].T
        else:
            K = np.linalg.solve(S, PHt.T).T
        H_lin = H
        n += 1
        dx = x_p + K @ (e - H @ (x_p - x)) - x
        step = math.hypot(float(dx[0]), float(dx[2]))
        if not np.isfinite(dx).all():
            break                        # garbage, for the caller's guard
        if n > 1 and not step >= tol_mm:
            break                        # converged; the first (plain) step is always tried
        alpha = 1.0
        accepted = False
        while True:
            xt = x + alpha * dx
            m = meas(xt)
            if m is not None:
                ht, Ht = m
                et = y - ht
                d = xt - x_p
                Jt = float(d @ Pinv @ d + et @ (rinv * et))
                if Jt <= J:
                    accepted = True
                    break
            alpha *= 0.5
            if alpha * step < tol_mm:
                break
        if not accepted:
            break                        # no descent left above the tolerance: x is final
        x, h, H, e, J = xt, ht, Ht, et, Jt
        if n >= iterations:
            break
    # Joseph form of eq. (5) with the gain of the last linearisation (at H_lin).
    IKH = np.eye(n_x) - K @ H_lin
    P = IKH @ P_p @ IKH.T + (K * r) @ K.T
    P = 0.5 * (P + P.T)
    return x, P, nis, n
