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

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.ekf import GATED, MISSING, OUT_OF_MODEL, REJECTED, USED, FloatArray
from psn_daemon.estimation.iekf import MeasureFn, iterated_update, wants_iteration
from psn_daemon.model.cylinder import cylinder_rows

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



class VecCore:
    """Vectorised h, H and batch Joseph update over all m sensors at once."""

    def __init__(self, cfg: PsnConfig, _scratch: bool = False) -> None:
        s = cfg.sensors
        self.m = len(s)
        self.sx = np.array([e.x for e in s], dtype=float)
        self.sy = np.array([e.y for e in s], dtype=float)
        self.ca = np.cos([e.alpha for e in s])
        self.sa = np.sin([e.alpha for e in s])
        beta = np.array([e.beta for e in s], dtype=float)
        self.b1, self.b2, self.b3, self.b4 = (beta[:, k].copy() for k in range(4))
        self.r = cfg.object.radius
        self.R = cfg.r_diag()
        self.gate = cfg.filter.gate_mahalanobis2
        self.iterations = cfg.filter.update_iterations
        self.tol_mm = cfg.filter.update_tol_mm
        self.iterate_above_mm = cfg.filter.update_iterate_above_mm
        #: h and H at the iterates of the iterated update (a second core, so that the prior's
        #: h, H3 and valid above stay what step() reports)
        self._ivec = VecCore(cfg, _scratch=True) if self.iterations > 1 and not _scratch \
            else None
        #: linearisations of h the last update used (0: no update, 1: plain eq. (5))
        self.n_iter = 0
        # Detail of the last update, read by FastEkf.step().
        self.status = np.full(self.m, MISSING, dtype=np.int8)
        self.h = np.zeros(self.m)
        self.H3 = np.zeros((self.m, 3))
        self.valid = np.zeros(self.m, dtype=bool)
        self.nu = np.zeros(self.m)

    def measure(self, x0: float, x2: float, x4: float) -> None:
        """Eqs. (1), (2) through ^Si T_G: h (mV) and H's non-zero columns at ``(q1, q2, lambda)``
        (mm, mm, –) for all sensors; sets ``valid`` (in model). Call under
        ``np.errstate(all="ignore")``, as :meth:`update` does."""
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
        def meas(x: FloatArray) -> tuple[FloatArray, FloatArray] | None:
            self.measure(float(x[0]), float(x[2]), float(x[4]))
            if not self.valid[idx].all():
                return None
            H = np.zeros((idx.size, 5))
            H[:, _COLS] = self.H3[idx]
            return self.h[idx], H
        return meas

    def update(self, x: tuple[float, ...], p: tuple[float, ...], y: FloatArray
               ) -> tuple[tuple[float, ...], tuple[float, ...], bool, float, int, int]:
        """Eq. (5) update of ``(x, P)`` (P as its 15-entry upper triangle) with ``y`` (mV).

        Returns ``(x, p, rejected, nis, n_out_of_model, n_gated)``; fills ``status`` and ``nu``.
        """
        with np.errstate(all="ignore"):
            return self._update(x, p, y)

    def _update(self, x: tuple[float, ...], p: tuple[float, ...], y: FloatArray
                ) -> tuple[tuple[float, ...], tuple[float, ...], bool, float, int, int]:
        self.measure(x[0], x[2], x[4])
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
        P33 = pa[_FULL33]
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
        Pc = pa[_FULLC]
        P = pa[_FULL]
        PHt = Pc @ H3u.T                                    # (5, k)
        S = H3u @ PHt[_COLS]                                # (k, k)
        S = 0.5 * (S + S.T)
        S.flat[:: idx.size + 1] += ru
        try:
            sol = np.linalg.solve(S, np.column_stack((PHt.T, nuu)))
        except np.linalg.LinAlgError:
            sol = np.full((idx.size, 6), np.nan)
        K = sol[:, :5].T                                    # (5, k)
        nis = float(nuu @ sol[:, 5])
        dx = K @ nuu
        xv = np.asarray(x) + dx
        if self._ivec is not None and wants_iteration(float(dx[0]), float(dx[2]),
                                                      self.iterate_above_mm):
            # A large plain step: the iterated update, from the prior again.
            return self._iterated(x, p, y, idx, n_oom, n_gated)
        IKH = _I5.copy()
        IKH[:, _COLS] -= K @ H3u
        Pn = IKH @ P @ IKH.T + (K * ru) @ K.T
        Pn = 0.5 * (Pn + Pn.T)
        if np.isfinite(xv).all() and np.isfinite(Pn).all() and (np.diag(Pn) > 0.0).all() \
                and math.isfinite(nis):
            return tuple(xv.tolist()), tuple(Pn[_IU].tolist()), False, nis, n_oom, n_gated
        status[idx] = REJECTED
        self.n_iter = 0
        return x, p, True, math.nan, n_oom, n_gated

    def _iterated(self, x: tuple[float, ...], p: tuple[float, ...], y: FloatArray,
                  idx: NDArray[np.intp], n_oom: int, n_gated: int
                  ) -> tuple[tuple[float, ...], tuple[float, ...], bool, float, int, int]:
        """The iterated update (:func:`~.iekf.iterated_update`) over the sensors ``idx``."""
        assert self._ivec is not None
        H0 = np.zeros((idx.size, 5))
        H0[:, _COLS] = self.H3[idx]
        try:
            xv, Pn, nis, n_iter = iterated_update(
                np.asarray(x), np.asarray(p)[_FULL], y[idx], self.R[idx], self.h[idx], H0,
                self._ivec.measure_used(idx), self.iterations, self.tol_mm)
        except np.linalg.LinAlgError:
            xv, Pn, nis, n_iter = np.asarray(x), np.full((5, 5), np.nan), math.nan, 0
        if np.isfinite(xv).all() and np.isfinite(Pn).all() and (np.diag(Pn) > 0.0).all() \
                and math.isfinite(nis):
            self.n_iter = n_iter
            return tuple(xv.tolist()), tuple(Pn[_IU].tolist()), False, nis, n_oom, n_gated
        self.status[idx] = REJECTED
        self.n_iter = 0
        return x, p, True, math.nan, n_oom, n_gated


