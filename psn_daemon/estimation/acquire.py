"""Start from nothing: candidate object states from one frame of signals, with no x0.

The measurement model, eqs. (1) and (2) through ^Si T_G, is linear in the reflectance gain:
``h(q1, q2, lambda) = lambda * g(q1, q2)`` with ``g = h(q1, q2, 1)``. So for every position
on a grid over the sensors' field of view the best lambda is a weighted least-squares ratio,

    lambda*(q) = sum_i g_i y_i / r_i  /  sum_i g_i^2 / r_i,

and the cost ``J(q) = sum_i (y_i - lambda* g_i)^2 / r_i`` is the cost minimised over lambda
exactly (lambda profiled out). A sensor out of the model's domain at ``q`` predicts no signal
there, so a sensor that sees nothing is evidence too. The domain is the model's own: ``g`` is
:func:`~psn_daemon.model.cylinder.cylinder_rows` at ``lambda = 1`` over every cell (its line of
sight meets the circle, eq. (1)'s ``d + beta4 > 0`` and ``cos(beta3 theta) > 0``, and an
incidence limit where the model has one), so the grid and the filters agree on which sensors
can see the object. The few lowest, well-separated local minima of J are the hypotheses handed to
the filters of :mod:`psn_daemon.estimation.supervisor`, which refine them with the iterated
update and keep the one the data favour.

Why a grid and not one Gauss-Newton start: J has several basins (q2 against lambda is nearly
collinear, and a symmetric layout mirrors q1), and eq. (1)'s 1/d^2 makes a single linearised
step from far away overshoot out of the domain. One evaluation of the grid is one vectorised
pass over (cells x sensors), done once per acquisition, not per frame.

Units: mm, mV, mV^2; frame G. No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.supervisor import FieldOfView
from psn_daemon.model.cylinder import cylinder_rows
from psn_daemon.model.measurement import SensorArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Hypothesis:
    """One candidate start: position (mm, G), reflectance gain and the grid cost J (mV^2/r)."""

    q1: float
    q2: float
    lam: float
    cost: float


class GridSearch:
    """The precomputed grid of :class:`FieldOfView` for one sensor array and a cylinder of
    ``arr.radius`` (mm), see the module doc. ``sin_max`` is ``sin(theta_max)`` of the model's
    incidence limit (1: none beyond the circle's, the paper's cylinder; the estimated-radius
    model's ``CylinderRadius.sin_max``)."""

    def __init__(self, arr: SensorArray, fov: FieldOfView | None = None,
                 sin_max: float = 1.0) -> None:
        self.fov = fov = fov or FieldOfView()
        q1 = np.arange(fov.q1_range[0], fov.q1_range[1] + 1e-9, fov.step)
        q2 = np.arange(fov.q2_range[0], fov.q2_range[1] + 1e-9, fov.step)
        self.shape = (q1.size, q2.size)
        Q1, Q2 = np.meshgrid(q1, q2, indexing="ij")
        self.q1 = Q1.ravel()
        self.q2 = Q2.ravel()
        b = arr.beta
        with np.errstate(all="ignore"):
            # every cell at once: the cells broadcast (cells, 1) against the sensors (m,)
            cq1: Any = self.q1[:, None]
            cq2: Any = self.q2[:, None]
            c = cylinder_rows(cq1, cq2, 1.0, arr.radius, arr.sx, arr.sy, arr.cos_a, arr.sin_a,
                              b[:, 0], b[:, 1], b[:, 2], b[:, 3], sin_max=sin_max)
        #: (cells, m): eq. (1) at lambda = 1 for each cell, 0 where out of the model's domain
        self.g = np.where(c.valid, c.h, 0.0)

    def search(self, y: FloatArray, r: FloatArray, k: int = 3,
               min_separation: float = 12.0) -> list[Hypothesis]:
        """The ``k`` best well-separated hypotheses for signals ``y`` (m,), mV, with noise
        variances ``r`` (m,), mV^2. Sensors with a non-finite ``y`` are left out.

        Minima closer than ``min_separation`` mm to a better one are skipped, so the
        hypotheses are distinct basins rather than neighbouring cells of one.
        """
        y = np.asarray(y, dtype=float)
        # a reading beyond any ADC's range is garbage, not a signal: left out like a missing one
        ok = np.isfinite(y) & (np.abs(y) < 1e6)
        yy = np.where(ok, y, 0.0)
        wgt = np.where(ok, 1.0 / r, 0.0)
        g = self.g
        gy = g @ (yy * wgt)
        gg = (g * g) @ wgt
        lo, hi = self.fov.lam_range
        with np.errstate(all="ignore"):
            lam = np.where(gg > 0.0, gy / gg, lo)
        lam = np.clip(lam, lo, hi)
        res = yy[None, :] - lam[:, None] * g
        cost = (res * res) @ wgt
        order = np.argsort(cost, kind="stable")
        out: list[Hypothesis] = []
        sep2 = min_separation * min_separation
        for i in order:
            q1, q2 = float(self.q1[i]), float(self.q2[i])
            if any((q1 - h.q1) ** 2 + (q2 - h.q2) ** 2 < sep2 for h in out):
                continue
            out.append(Hypothesis(q1=q1, q2=q2, lam=float(lam[i]), cost=float(cost[i])))
            if len(out) == k:
                break
        return out
