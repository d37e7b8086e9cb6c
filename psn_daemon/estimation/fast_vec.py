"""The numpy ("vector") path of :class:`~.fast_ekf.FastEkf`, for many sensors.

The batch update of eq. (5) exactly as :class:`~.ekf.Ekf` computes it (Joseph form, K by a
linear solve), but with the structure used: H has non-zeros only in columns 0, 2, 4 (q1, q2,
lambda), so ``S = H3 P33 H3^T + R`` and ``P H^T = P[:, (0, 2, 4)] H3^T``; R is diagonal, so
``K R K^T = (K * r) K^T``; one solve gives both K and the NIS. h and H of eqs. (1), (2) come
from :func:`psn_daemon.model.cylinder.cylinder_rows`, the reference's own vectorised form
(out-of-model rows masked before they are evaluated, so no NaN is ever formed).
Units: mm, s, mV, as in :mod:`psn_daemon.model`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.ekf import GATED, MISSING, OUT_OF_MODEL, REJECTED, USED, FloatArray
from psn_daemon.estimation.iekf import MeasureFn, iterated_update, wants_iteration
from psn_daemon.model.cylinder import cylinder_rows
from psn_daemon.model.measurement import SensorArray
from psn_daemon.model.objects import Cylinder, ObjectModel, object_model

_COLS = np.array([0, 2, 4])
# Map from the 5×5 matrix to the 15-tuple of its upper triangle (row by row) and back.
_IU = np.triu_indices(5)
_FULL = np.empty((5, 5), dtype=np.intp)
for _k, (_i, _j) in enumerate(zip(*_IU, strict=True)):
    _FULL[_i, _j] = _FULL[_j, _i] = _k

#: Index arrays into the 15-entry upper triangle: P33 = P[(0,2,4)][:, (0,2,4)], Pc = P[:, (0,2,4)].
_FULL33 = _FULL[np.ix_(_COLS, _COLS)]
_FULLC = _FULL[:, _COLS]
_I5 = np.eye(5)


@dataclass(frozen=True, eq=False)
class Packing:
    """Index tables between an n×n symmetric P and its packed upper triangle (row by row,
    ``n (n + 1) / 2`` entries), for a measurement whose H is non-zero in columns ``cols``
    only: ``full`` maps (i, j) to the packed index, ``iu`` is the triangle, ``full_cc`` and
    ``full_c`` pick ``P[cols][:, cols]`` and ``P[:, cols]`` from the packed tuple."""

    n: int
    cols: NDArray[np.intp]
    iu: tuple[NDArray[np.intp], NDArray[np.intp]]
    full: NDArray[np.intp]
    full_cc: NDArray[np.intp]
    full_c: NDArray[np.intp]
    eye: FloatArray


def packing(n: int, cols: tuple[int, ...]) -> Packing:
    """The :class:`Packing` of an n-state filter with H's non-zero columns ``cols``."""
    if n == 5 and cols == (0, 2, 4):
        return _PACK5
    iu = np.triu_indices(n)
    full = np.empty((n, n), dtype=np.intp)
    for k, (i, j) in enumerate(zip(*iu, strict=True)):
        full[i, j] = full[j, i] = k
    c = np.array(cols, dtype=np.intp)
    return Packing(n=n, cols=c, iu=iu, full=full, full_cc=full[np.ix_(c, c)],
                   full_c=full[:, c], eye=np.eye(n))


_PACK5 = Packing(n=5, cols=_COLS, iu=_IU, full=_FULL, full_cc=_FULL33, full_c=_FULLC, eye=_I5)


class VecCore:
    """Vectorised h, H and batch Joseph update over all m sensors at once."""

    def __init__(self, cfg: PsnConfig, _scratch: bool = False,
                 model: ObjectModel | None = None) -> None:
        self.model = object_model(cfg) if model is None else model
        #: the fixed cylinder runs its own vectorised form directly (the common case)
        self._cyl = isinstance(self.model, Cylinder)
        self.pk = packing(self.model.n_state, self.model.h_cols)
        self._arr = SensorArray.from_config(cfg)
        s = cfg.sensors
        self.m = len(s)
        self.sx = np.array([e.x for e in s], dtype=float)
        self.sy = np.array([e.y for e in s], dtype=float)
        self.ca = np.cos([e.alpha for e in s])
        self.sa = np.sin([e.alpha for e in s])
        beta = np.array([e.beta for e in s], dtype=float)
        self.b1, self.b2, self.b3, self.b4 = (beta[:, k].copy() for k in range(4))
        self.r = self.model.radius if isinstance(self.model, Cylinder) else cfg.object.radius
        rr = getattr(self.model, "x5_range", None)
        #: the sixth state's range (6-state models: the radius's), None for the others
        self.radius_range: tuple[float, float] | None = rr
        self.R = cfg.r_diag()
        self.gate = cfg.filter.gate_mahalanobis2
        self.iterations = cfg.filter.update_iterations
        self.tol_mm = cfg.filter.update_tol_mm
        self.iterate_above_mm = cfg.filter.update_iterate_above_mm
        #: h and H at the iterates of the iterated update (a second core, so that the prior's
        #: h, H3 and valid above stay what step() reports)
        self._ivec = VecCore(cfg, _scratch=True, model=self.model) \
            if self.iterations > 1 and not _scratch else None
        #: linearisations of h the last update used (0: no update, 1: plain eq. (5))
        self.n_iter = 0
        # Detail of the last update, read by FastEkf.step().
        self.status = np.full(self.m, MISSING, dtype=np.int8)
        self.h = np.zeros(self.m)
        self.H3 = np.zeros((self.m, len(self.pk.cols)))
        self.valid = np.zeros(self.m, dtype=bool)
        self.nu = np.zeros(self.m)

    def measure(self, x0: float, x2: float, x4: float, x5: float = math.nan) -> None:
        """Eqs. (1), (2) through ^Si T_G: h (mV) and H's non-zero columns at ``(q1, q2, lambda)``
        (mm, mm, –) for all sensors (``x5``: the radius state, mm, of the estimated-radius
        model); sets ``valid`` (in model). Call under ``np.errstate(all="ignore")``, as
        :meth:`update` does."""
        if not self._cyl:
            x = (x0, 0.0, x2, 0.0, x4, x5)[: self.pk.n]
            mm = self.model.measure(np.array(x), self._arr)
            self.H3[:] = mm.H[:, self.pk.cols]
            self.h = mm.h
            self.valid = mm.valid
            return
        c = cylinder_rows(x0, x2, x4, self.r, self.sx, self.sy, self.ca, self.sa, self.b1,
                          self.b2, self.b3, self.b4)
        H3 = self.H3
        H3[:, 0] = c.dq1
        H3[:, 1] = c.dq2
        H3[:, 2] = c.dlam
        self.h = c.h
        self.valid = c.valid

    def measure_used(self, idx: NDArray[np.intp]) -> MeasureFn:
        """``meas(x) -> (h, H)`` over the sensors ``idx`` (H as (k, 5)), None when any of them is
        out of model at ``x``: the measurement function of the iterated update."""
        pk = self.pk

        def meas(x: FloatArray) -> tuple[FloatArray, FloatArray] | None:
            self.measure(*self._args(x))
            if not self.valid[idx].all():
                return None
            H = np.zeros((idx.size, pk.n))
            H[:, pk.cols] = self.H3[idx]
            return self.h[idx], H
        return meas

    def _args(self, x: tuple[float, ...] | FloatArray) -> tuple[float, ...]:
        """What :meth:`measure` takes of a state: q1, q2, lambda (and r)."""
        if self.pk.n == 6:
            return float(x[0]), float(x[2]), float(x[4]), float(x[5])
        return float(x[0]), float(x[2]), float(x[4])

    def update(self, x: tuple[float, ...], p: tuple[float, ...], y: FloatArray
               ) -> tuple[tuple[float, ...], tuple[float, ...], bool, float, int, int]:
        """Eq. (5) update of ``(x, P)`` (P as its 15-entry upper triangle) with ``y`` (mV).

        Returns ``(x, p, rejected, nis, n_out_of_model, n_gated)``; fills ``status`` and ``nu``.
        """
        with np.errstate(all="ignore"):
            return self._update(x, p, y)

    def _update(self, x: tuple[float, ...], p: tuple[float, ...], y: FloatArray
                ) -> tuple[tuple[float, ...], tuple[float, ...], bool, float, int, int]:
        pk = self.pk
        if pk.n == 5:
            self.measure(x[0], x[2], x[4])
        else:
            self.measure(x[0], x[2], x[4], x[5])
        valid = self.valid
        missing = ~np.isfinite(y)
        status = self.status
        status[:] = OUT_OF_MODEL
        status[valid] = USED
        status[missing] = MISSING
        cand = valid & ~missing
        nu = np.where(cand, y - self.h, 0.0)
        self.nu = nu
        pa = np.asarray(p)
        P33 = pa[pk.full_cc]
        n_gated = 0
        if self.gate is not None and cand.any():
            H3 = self.H3
            s_ii = np.einsum("ij,jk,ik->i", H3, P33, H3) + self.R
            gated = cand & (nu * nu > self.gate * s_ii)
            status[gated] = GATED
            n_gated = int(gated.sum())
            cand &= ~gated
        n_oom = int(np.count_nonzero(status == OUT_OF_MODEL))
        idx = np.flatnonzero(cand)
        if not idx.size:
            self.n_iter = 0
            return x, p, False, math.nan, n_oom, n_gated
        self.n_iter = 1
        # Only H's columns 0, 2, 4 are non-zero and R is diagonal:
        #   P H^T = Pc H3^T with Pc = P[:, (0, 2, 4)],  S = H3 P33 H3^T + R,  K R K^T = (K r) K^T.
        # One solve of S gives both K = P H^T S^-1 and S^-1 nu (for the NIS). (The 3×3
        # information form via the push-through identity is faster but loses digits when
        # P is wide, e.g. right after initialisation, so the m×m solve is kept.)
        H3u = self.H3[idx]
        nuu = nu[idx]
        ru = self.R[idx]
        Pc = pa[pk.full_c]
        P = pa[pk.full]
        n = pk.n
        PHt = Pc @ H3u.T                                    # (n, k)
        S = H3u @ PHt[pk.cols]                              # (k, k)
        S = 0.5 * (S + S.T)
        S.flat[:: idx.size + 1] += ru
        try:
            sol = np.linalg.solve(S, np.column_stack((PHt.T, nuu)))
        except np.linalg.LinAlgError:
            sol = np.full((idx.size, n + 1), np.nan)
        K = sol[:, :n].T                                    # (n, k)
        nis = float(nuu @ sol[:, n])
        dx = K @ nuu
        xv = np.asarray(x) + dx
        if self._ivec is not None and wants_iteration(float(dx[0]), float(dx[2]),
                                                      self.iterate_above_mm):
            # A large plain step: the iterated update, from the prior again.
            return self._iterated(x, p, y, idx, n_oom, n_gated)
        IKH = pk.eye.copy()
        IKH[:, pk.cols] -= K @ H3u
        Pn = IKH @ P @ IKH.T + (K * ru) @ K.T
        Pn = 0.5 * (Pn + Pn.T)
        if np.isfinite(xv).all() and np.isfinite(Pn).all() and (np.diag(Pn) > 0.0).all() \
                and math.isfinite(nis):
            return self._clamped(xv), tuple(Pn[pk.iu].tolist()), False, nis, n_oom, n_gated
        status[idx] = REJECTED
        self.n_iter = 0
        return x, p, True, math.nan, n_oom, n_gated

    def _clamped(self, xv: FloatArray) -> tuple[float, ...]:
        """The posterior state as floats, the radius state kept in its range."""
        xt = xv.tolist()
        if self.radius_range is not None:
            lo, hi = self.radius_range
            xt[5] = min(max(xt[5], lo), hi)
        return tuple(xt)

    def _iterated(self, x: tuple[float, ...], p: tuple[float, ...], y: FloatArray,
                  idx: NDArray[np.intp], n_oom: int, n_gated: int
                  ) -> tuple[tuple[float, ...], tuple[float, ...], bool, float, int, int]:
        """The iterated update (:func:`~.iekf.iterated_update`) over the sensors ``idx``."""
        assert self._ivec is not None
        pk = self.pk
        H0 = np.zeros((idx.size, pk.n))
        H0[:, pk.cols] = self.H3[idx]
        try:
            xv, Pn, nis, n_iter = iterated_update(
                np.asarray(x), np.asarray(p)[pk.full], y[idx], self.R[idx], self.h[idx], H0,
                self._ivec.measure_used(idx), self.iterations, self.tol_mm)
        except np.linalg.LinAlgError:
            xv, Pn, nis, n_iter = np.asarray(x), np.full((pk.n, pk.n), np.nan), math.nan, 0
        if np.isfinite(xv).all() and np.isfinite(Pn).all() and (np.diag(Pn) > 0.0).all() \
                and math.isfinite(nis):
            self.n_iter = n_iter
            return self._clamped(xv), tuple(Pn[pk.iu].tolist()), False, nis, n_oom, n_gated
        self.status[idx] = REJECTED
        self.n_iter = 0
        return x, p, True, math.nan, n_oom, n_gated


