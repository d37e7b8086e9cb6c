"""The paper's EKF, eqs. (3)–(5), specialised for speed; same results as :class:`~.ekf.Ekf`.

Two implementations of one filter, chosen by the number of sensors m (:func:`make_ekf`):

- **scalar** (small m): pure Python floats and :mod:`math`, no numpy in the loop. It exploits
  the structure of the problem:

  * Phi of eq. (3) is block-sparse (two 2×2 constant-velocity blocks and a 1), so the
    prediction ``Phi P Phi^T + Q`` is 20 multiply-adds on the 15 unique entries of P.
  * H has non-zeros only in columns 0, 2, 4 (h depends on q1, q2, lambda, not on velocities).
  * h and H per sensor come from the object model's scalar form (``model.scalar_row``:
    :func:`psn_daemon.model.cylinder.cylinder_row` for the paper's cylinder), tested against
    the vectorised form the reference uses.
  * A 6-state model (the cylinder of estimated radius, the corner: :mod:`psn_daemon.model.objects`)
    runs the same prediction and sequential Joseph update written out for 21 unique entries of
    P and a fourth non-zero column of H (:meth:`FastEkf._predict6`, :meth:`FastEkf._update6`).
  * R is diagonal, so the batch update of eq. (5) equals m sequential scalar updates, all
    linearised at the prior ``x_{k+1|k}`` (each uses ``nu_j - H_j (x - x_prior)``, H_j at the
    prior): the posterior x and P, and the NIS (the sum of the sequential normalised
    innovations, a Cholesky factorisation of the batch S), are the batch ones exactly, up to
    rounding. Each scalar update keeps the Joseph form ``P = A P A^T + r k k^T``,
    ``A = I - k h``, computed explicitly, not simplified to ``P - k h P``.

- **vector** (large m): the batch update with numpy, using only H's three non-zero columns.

With ``filter.update.iterations > 1`` both paths first run the plain update above; only when
its step moves (q1, q2) by at least ``filter.update.iterate_above_mm`` do they hand the sensors
chosen at the prior to the iterated update of :mod:`~psn_daemon.estimation.iekf` (numpy,
batch, from the saved prior), exactly as the reference :class:`~.ekf.Ekf` does; h and H at
the iterates come from pass 1's arithmetic in Python floats (scalar,
:meth:`FastEkf._measure_used`) or from a second :class:`~psn_daemon.estimation.fast_vec.VecCore`
(vector). With 1 (the default) they run the
plain eq. (5) code above.

The batch innovation covariance S is built only by :meth:`FastEkf.step` (for its
:class:`~.ekf.StepResult`); :meth:`FastEkf.step_into` skips S and all per-step allocations.
"""

from __future__ import annotations

import math
from operator import itemgetter
from typing import Literal

import numpy as np

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.ekf import (
    GATED,
    MISSING,
    OUT_OF_MODEL,
    REJECTED,
    USED,
    Ekf,
    FloatArray,
    StepOut,
    StepResult,
    _extend,
    _step_tau,
)
from psn_daemon.estimation.fast_vec import _FULL, _IU, Packing, VecCore, packing
from psn_daemon.estimation.iekf import MeasureFn, iterated_update
from psn_daemon.model.objects import ObjectModel, object_model

#: Up to this many sensors the scalar path is faster than the numpy one (the crossover shows
#: in tools/bench_ekf.py --m 32 48 64; pure Python also has the steadier p99).
SCALAR_MAX_M = 48

_INF = math.inf


def _pack(P: FloatArray, pk: Packing | None = None) -> tuple[float, ...]:
    """Upper triangle of P (row by row), averaged with the lower one, as Python floats (15
    for 5 states, 21 for 6)."""
    P = np.asarray(P, dtype=float)
    return tuple((0.5 * (P + P.T))[_IU if pk is None else pk.iu].tolist())


def _unpack(p: tuple[float, ...], pk: Packing | None = None) -> FloatArray:
    """The full symmetric P from its packed upper triangle."""
    return np.asarray(p)[_FULL if pk is None else pk.full]


class FastEkf:
    """Drop-in for :class:`~.ekf.Ekf` (same constructor, ``step``, ``reset``, counters).

    :param mode: ``"scalar"``, ``"vector"`` or ``"auto"`` (scalar when m <= SCALAR_MAX_M).
    :param model: the object model (:mod:`psn_daemon.model.objects`); default the one the
        config's ``object:`` section names (the fixed cylinder unless it names another). With
        the estimated-radius model the state has 6 entries (``x[5] = r``, mm), P 21 packed
        ones, and :class:`~.ekf.StepOut` must be made with ``n_state=6``.
    """

    def __init__(self, cfg: PsnConfig, mode: Literal["auto", "scalar", "vector"] = "auto",
                 model: ObjectModel | None = None) -> None:
        self.cfg = cfg
        self.model: ObjectModel = object_model(cfg) if model is None else model
        n = self.n_state = self.model.n_state
        self._pk = pk = packing(n, self.model.h_cols)
        self._iu_i: tuple[int, ...] = tuple(int(i) for i in pk.iu[0])
        self._iu_j: tuple[int, ...] = tuple(int(j) for j in pk.iu[1])
        self._diag = itemgetter(*(int(pk.full[i, i]) for i in range(n)))
        self._row = self.model.scalar_row
        self._k0, self._k1, self._k2 = (*self.model.scalar_consts, 0.0, 0.0, 0.0)[:3]
        #: the sixth state's range and random walk (the radius, mm and mm²/s; the corner's
        #: orientation, unbounded and rad²/s)
        self._r_lo = self._r_hi = math.nan
        self._qr = 0.0
        if n == 6:
            self._r_lo, self._r_hi = self.model.x5_range          # type: ignore[attr-defined]
            self._qr = self.model.x5_psd                          # type: ignore[attr-defined]
            self._predict = self._predict6            # type: ignore[method-assign]
            self._update = self._update6              # type: ignore[method-assign]
        elif n != 5:
            raise ValueError(f"no filter for a {n}-state model {self.model.kind!r}")
        self.m = len(cfg.sensors)
        if mode == "auto":
            mode = "scalar" if self.m <= SCALAR_MAX_M else "vector"
        if mode not in ("scalar", "vector"):
            raise ValueError(f"mode must be auto, scalar or vector, got {mode!r}")
        self.mode = mode
        self.names = cfg.sensor_names
        self.R_diag = cfg.r_diag()
        self._sensors = tuple(
            (s.x, s.y, math.cos(s.alpha), math.sin(s.alpha), *map(float, s.beta), float(rv))
            for s, rv in zip(cfg.sensors, self.R_diag, strict=True))
        f = cfg.filter
        self._gate = f.gate_mahalanobis2
        self._max_gap = f.max_gap_s
        pn = f.process_noise
        self._cwna = pn.model == "cwna"
        self._qa, self._qb = pn.accel_psd
        self._ql = pn.lambda_psd
        self._qd = tuple(v * pn.step_rate_hz for v in pn.per_step)
        self._vec = VecCore(cfg, model=self.model) if mode == "vector" else None
        self._iters = f.update_iterations
        self._tol_mm = f.update_tol_mm
        self._iter_above = f.update_iterate_above_mm
        #: the scalar path runs the iterated update (numpy, batch) when more than 1 iteration
        self._ivec: bool = mode == "scalar" and self._iters > 1
        self._n_iter = 0
        self.n_out_of_model = 0
        self.n_gated = 0
        self.n_steps = 0
        self.n_rejected = 0
        self.n_resets = 0
        # Filled by each step; read by step() to build a StepResult.
        self._status: list[int] | np.ndarray = [MISSING] * self.m
        self._hrow: list[tuple[float, float, float, float] | None] = [None] * self.m
        self._nu = [math.nan] * self.m
        self._nis = math.nan
        self._prior: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
        # Without filter.x0 the state stays NaN until reset(x0=...); stepping it is an error.
        self.reset(x0=np.full(n, math.nan) if f.x0 is None else None)

    # -- state ----------------------------------------------------------------------------

    def reset(self, x0: FloatArray | None = None, P0: FloatArray | None = None) -> None:
        """Return to the configured (or given) initial state and forget the time origin.

        :raises ConfigError: no ``x0`` given and the config has no ``filter.x0``.
        """
        f = self.cfg.filter
        x = tuple(float(v) for v in (f.start_state() if x0 is None
                                     else np.asarray(x0, dtype=float)))
        if self.n_state == 5:
            self._x = x
            self._p = _pack(np.diag(f.p0) if P0 is None else P0)
        else:
            self._x, P = _extend(x, f.p0 if P0 is None else P0, self.model)
            self._p = _pack(P, self._pk)
        self.t: float | None = None

    @property
    def x(self) -> FloatArray:
        """State ``[q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]`` (and ``r`` mm with the
        estimated radius) (a new array)."""
        return np.array(self._x)

    @property
    def x_tuple(self) -> tuple[float, ...]:
        """The state as Python floats, five (six with the radius) (no copy, no numpy)."""
        return self._x

    @property
    def p_tuple(self) -> tuple[float, ...]:
        """P's upper triangle, row by row, as 15 Python floats (P[0,0] at 0, P[2,2] at 9); 21
        with the radius state (P[2,2] at 11)."""
        return self._p

    def scale_covariance(self, factors: tuple[float, ...]) -> None:
        """``P <- D P D`` with ``D = diag(factors)`` (one factor per state), in place: a fading
        memory on chosen states that keeps x, the time origin and the counters."""
        f = factors
        self._p = tuple(v * f[i] * f[j]
                        for v, i, j in zip(self._p, self._iu_i, self._iu_j, strict=True))

    @property
    def P(self) -> FloatArray:
        """Full covariance, n × n (a new array)."""
        return _unpack(self._p, self._pk)

    # -- stepping -----------------------------------------------------------------------------

    def _advance(self, t: float, y: FloatArray) -> tuple[float, bool, bool]:
        """Predict to ``t`` (s) and update with ``y`` (mV); returns ``(tau, reinit, rejected)``."""
        tau = _step_tau(self.t, t, self._max_gap)
        reinit = self.t is None
        if reinit and self._x[0] != self._x[0]:
            self.cfg.filter.start_state()      # never started: the error says how to start it
        if tau < 0.0:
            self.reset()
            self.n_resets += 1
            reinit = True
            tau = 0.0
        elif tau > 0.0:
            self._predict(tau)
        self.t = t
        vec = self._vec
        if vec is not None:
            ya = np.asarray(y, dtype=float).reshape(-1)
            if ya.shape != (self.m,):
                raise ValueError(f"expected {self.m} signals, got shape {ya.shape}")
            self._prior = (self._x, self._p)
            self._x, self._p, rejected, self._nis, n_oom, n_gated = vec.update(
                self._x, self._p, ya)
            self._status = vec.status
            self._n_iter = vec.n_iter
        else:
            yl = y.tolist() if isinstance(y, np.ndarray) else list(y)
            if len(yl) != self.m:
                raise ValueError(f"expected {self.m} signals, got {len(yl)}")
            rejected, n_oom, n_gated = self._update(yl)
        self.n_out_of_model += n_oom
        self.n_gated += n_gated
        self.n_rejected += rejected
        self.n_steps += 1
        return tau, reinit, rejected

    def step_into(self, t: float, y: FloatArray, out: StepOut) -> StepOut:
        """Like :meth:`step` but writes into ``out`` and returns it: no StepResult, no S, no
        per-sensor arrays allocated (the daemon's path). ``out.h_pred`` and ``out.innovation``
        are filled too when ``out`` was made with ``detail=True``."""
        tau, reinit, rejected = self._advance(t, y)
        out.x[:] = self._x
        out.P[:] = np.asarray(self._p)[self._pk.full]
        st = self._status
        out.status[:] = st
        out.t, out.tau, out.nis, out.reinit, out.rejected = t, tau, self._nis, reinit, rejected
        out.iterations = self._n_iter
        if isinstance(st, list):
            out.n_used = st.count(USED)
            out.n_missing = st.count(MISSING)
            out.n_out_of_model = st.count(OUT_OF_MODEL)
            out.n_gated = st.count(GATED)
        else:
            counts = np.bincount(st, minlength=5)
            out.n_used, out.n_missing, out.n_out_of_model, out.n_gated = counts[:4].tolist()
        if out.h_pred is not None:
            self._detail_into(out)
        return out

    def step_row(self, t: float, y: FloatArray | list[float]) -> tuple[float, ...]:
        """Like :meth:`step_into` but returns only the numbers of a row of the estimates CSV, as
        Python numbers with no numpy in between (the offline path): ``(q1, q1_dot, q2, q2_dot,
        lambda)`` (mm, mm/s, –), the diagonal of P (their squares), the NIS (NaN without an
        update) and n_used (an int)."""
        self._advance(t, y)
        st = self._status
        n_used = st.count(USED) if isinstance(st, list) else int(np.count_nonzero(st == USED))
        return (*self._x, *self._diag(self._p), self._nis, n_used)

    def _detail_into(self, out: StepOut) -> None:
        """Fill ``out.h_pred`` and ``out.innovation`` (see :meth:`detail_lists`)."""
        h, nu, _ = self.detail_lists()
        out.h_pred[:] = h
        out.innovation[:] = nu

    def detail_lists(self) -> tuple[list[float], list[float], list[int]]:
        """The last step's per-sensor detail as new Python lists (m,), as :meth:`step` reports
        it: h at the prior, mV (NaN out of model); ``y - h`` at the prior for the used sensors,
        mV (NaN elsewhere); the status code per sensor. No numpy on the scalar path, so a
        1 kHz loop can hand it to inspection sinks cheaply."""
        st = self._status
        vec = self._vec
        if vec is not None:
            return (np.where(vec.valid, vec.h, math.nan).tolist(),
                    np.where(st == USED, vec.nu, math.nan).tolist(), st.tolist())
        nan = math.nan
        nus = self._nu
        return ([nan if row is None else row[0] for row in self._hrow],
                [nus[i] if c == USED else nan for i, c in enumerate(st)], list(st))

    def step(self, t: float, y: FloatArray) -> StepResult:
        """One sample, as :meth:`.ekf.Ekf.step`: predict over ``tau = t - t_prev`` (s), update
        with the signals ``y`` (mV, NaN/inf = no sample); returns the full :class:`StepResult`
        including the batch innovation covariance S of eq. (5) over the used sensors."""
        tau, reinit, rejected = self._advance(t, y)
        st = np.array(self._status, dtype=np.int8)
        used = st == USED
        x_prior, p_prior = self._prior
        pa = np.asarray(p_prior)
        pk = self._pk
        P_prior = pa[pk.full]
        vec = self._vec
        if vec is not None:
            h_pred = np.where(vec.valid, vec.h, math.nan)
            H3u = vec.H3[used]
            nu = vec.nu
        else:
            hrow = self._hrow
            h_pred = np.array([math.nan if row is None else row[0] for row in hrow])
            H3u = np.array([hrow[i][1:] for i, c in enumerate(self._status) if c == USED]
                           ).reshape(-1, len(pk.cols))
            nu = np.array(self._nu)
        k = len(H3u)
        if k:
            # Batch S of eq. (5) over the used sensors: H has non-zeros in columns 0, 2, 4 (and
            # 5, the radius) only.
            S = H3u @ pa[pk.full_cc] @ H3u.T
            S = 0.5 * (S + S.T)
            S.flat[:: k + 1] += self.R_diag[used]
        else:
            S = np.zeros((0, 0))
        innovation = np.where(used, nu, math.nan)
        return StepResult(t=t, tau=tau, x=self.x, P=self.P, x_prior=np.array(x_prior),
                          P_prior=P_prior, h_pred=h_pred, innovation=innovation, S=S,
                          nis=self._nis, used=used, missing=st == MISSING,
                          out_of_model=st == OUT_OF_MODEL, gated=st == GATED,
                          reinit=reinit, rejected=rejected, iterations=self._n_iter)

    # -- eq. (5), prediction --------------------------------------------------------------

    def _predict(self, tau: float) -> None:
        """Eq. (5): ``x = Phi x``, ``P = Phi P Phi^T + Q(tau)``, Phi of eq. (3), on 15 floats;
        ``tau`` in s."""
        t = tau
        x0, x1, x2, x3, x4 = self._x
        (p00, p01, p02, p03, p04, p11, p12, p13, p14,
         p22, p23, p24, p33, p34, p44) = self._p
        self._x = (x0 + t * x1, x1, x2 + t * x3, x3, x4)
        # Phi P Phi^T for Phi = blockdiag([[1, t], [0, 1]], [[1, t], [0, 1]], 1).
        a01 = p01 + t * p11
        a23 = p23 + t * p33
        n00 = p00 + t * p01 + t * a01
        n02 = p02 + t * p12 + t * (p03 + t * p13)
        n22 = p22 + t * p23 + t * a23
        n03 = p03 + t * p13
        n12 = p12 + t * p13
        n04 = p04 + t * p14
        n24 = p24 + t * p34
        if self._cwna:
            t2 = t * t
            qa, qb = self._qa, self._qb
            n00 += qa * t2 * t / 3.0
            a01 += qa * t2 / 2.0
            p11 += qa * t
            n22 += qb * t2 * t / 3.0
            a23 += qb * t2 / 2.0
            p33 += qb * t
            p44 += self._ql * t
        else:
            q0, q1, q2, q3, q4 = self._qd
            n00 += q0 * t
            p11 += q1 * t
            n22 += q2 * t
            p33 += q3 * t
            p44 += q4 * t
        self._p = (n00, a01, n02, n03, n04, p11, n12, p13, p14, n22, a23, n24, p33, p34, p44)

    # -- eq. (5), update --------------------------------------------------------------------

    def _update(self, y: list[float]) -> tuple[bool, int, int]:
        """Eq. (5) update as sequential scalar Joseph updates.

        Returns ``(rejected, n_out_of_model, n_gated)`` for this step.
        """
        X0, _, X2, _, X4 = xp = self._x
        pp = self._p
        self._prior = (xp, pp)
        row_fn = self._row
        k0, k1 = self._k0, self._k1
        gate = self._gate
        status = self._status
        hrow = self._hrow
        nus = self._nu
        cand: list[int] = []
        # Pass 1: h and H at the prior for every sensor (eqs. (1), (2) through ^Si T_G).
        for i, (sx, sy, ca, sa, b1, b2, b3, b4, _rv) in enumerate(self._sensors):
            row = row_fn(X0, X2, X4, sx, sy, ca, sa, b1, b2, b3, b4, k0, k1)
            hrow[i] = row
            yi = y[i]
            if row is None:
                status[i] = MISSING if not -_INF < yi < _INF else OUT_OF_MODEL
                continue
            hh = row[0]
            if not -_INF < yi < _INF:
                status[i] = MISSING
                continue
            status[i] = USED
            nus[i] = yi - hh
            cand.append(i)
        if gate is not None and cand:
            (p00, p01, p02, p03, p04, p11, p12, p13, p14,
             p22, p23, p24, p33, p34, p44) = pp
            keep = []
            for i in cand:
                _, a, b, c = hrow[i]
                s = (a * (p00 * a + p02 * b + p04 * c) + b * (p02 * a + p22 * b + p24 * c)
                     + c * (p04 * a + p24 * b + p44 * c) + self._sensors[i][8])
                nu = nus[i]
                if nu * nu > gate * s:
                    status[i] = GATED
                else:
                    keep.append(i)
            cand = keep
        n_oom = status.count(OUT_OF_MODEL)
        n_gated = status.count(GATED)
        if not cand:
            self._nis = math.nan
            self._n_iter = 0
            return False, n_oom, n_gated
        self._n_iter = 1
        # Pass 2: sequential scalar updates, each in Joseph form.
        x0, x1, x2, x3, x4 = xp
        (p00, p01, p02, p03, p04, p11, p12, p13, p14,
         p22, p23, p24, p33, p34, p44) = pp
        nis = 0.0
        sens = self._sensors
        for i in cand:
            _, a, b, c = hrow[i]
            rv = sens[i][8]
            v = nus[i] - (a * (x0 - X0) + b * (x2 - X2) + c * (x4 - X4))
            # f = P h^T
            f0 = p00 * a + p02 * b + p04 * c
            f1 = p01 * a + p12 * b + p14 * c
            f2 = p02 * a + p22 * b + p24 * c
            f3 = p03 * a + p23 * b + p34 * c
            f4 = p04 * a + p24 * b + p44 * c
            s = a * f0 + b * f2 + c * f4 + rv
            inv = 1.0 / s
            k0 = f0 * inv
            k1 = f1 * inv
            k2 = f2 * inv
            k3 = f3 * inv
            k4 = f4 * inv
            x0 += k0 * v
            x1 += k1 * v
            x2 += k2 * v
            x3 += k3 * v
            x4 += k4 * v
            nis += v * v * inv
            # Joseph form: AP = (I - k h) P = P - k f^T; P' = AP (I - k h)^T + r k k^T
            #            = AP - g k^T + r k k^T with g = AP h^T.
            m00 = p00 - k0 * f0
            m01 = p01 - k0 * f1
            m02 = p02 - k0 * f2
            m03 = p03 - k0 * f3
            m04 = p04 - k0 * f4
            m10 = p01 - k1 * f0
            m11 = p11 - k1 * f1
            m12 = p12 - k1 * f2
            m13 = p13 - k1 * f3
            m14 = p14 - k1 * f4
            m20 = p02 - k2 * f0
            m22 = p22 - k2 * f2
            m23 = p23 - k2 * f3
            m24 = p24 - k2 * f4
            m30 = p03 - k3 * f0
            m32 = p23 - k3 * f2
            m33 = p33 - k3 * f3
            m34 = p34 - k3 * f4
            m40 = p04 - k4 * f0
            m42 = p24 - k4 * f2
            m44 = p44 - k4 * f4
            e0 = rv * k0 - (m00 * a + m02 * b + m04 * c)
            e1 = rv * k1 - (m10 * a + m12 * b + m14 * c)
            e2 = rv * k2 - (m20 * a + m22 * b + m24 * c)
            e3 = rv * k3 - (m30 * a + m32 * b + m34 * c)
            e4 = rv * k4 - (m40 * a + m42 * b + m44 * c)
            p00 = m00 + e0 * k0
            p01 = m01 + e0 * k1
            p02 = m02 + e0 * k2
            p03 = m03 + e0 * k3
            p04 = m04 + e0 * k4
            p11 = m11 + e1 * k1
            p12 = m12 + e1 * k2
            p13 = m13 + e1 * k3
            p14 = m14 + e1 * k4
            p22 = m22 + e2 * k2
            p23 = m23 + e2 * k3
            p24 = m24 + e2 * k4
            p33 = m33 + e3 * k3
            p34 = m34 + e3 * k4
            p44 = m44 + e4 * k4
        if self._ivec and math.hypot(x0 - X0, x2 - X2) >= self._iter_above:
            # A large plain step (acquisition): the iterated update, from the saved prior.
            return self._iterated(y, cand, n_oom, n_gated)
        # Guard: no NaN or inf may reach the state, and variances stay positive.
        tot = (x0 + x1 + x2 + x3 + x4 + p00 + p01 + p02 + p03 + p04 + p11 + p12 + p13 + p14
               + p22 + p23 + p24 + p33 + p34 + p44 + nis)
        if (-_INF < tot < _INF and p00 > 0.0 and p11 > 0.0 and p22 > 0.0 and p33 > 0.0
                and p44 > 0.0):
            self._x = (x0, x1, x2, x3, x4)
            self._p = (p00, p01, p02, p03, p04, p11, p12, p13, p14,
                       p22, p23, p24, p33, p34, p44)
            self._nis = nis
            return False, n_oom, n_gated
        for i in cand:
            status[i] = REJECTED
        self._nis = math.nan
        self._n_iter = 0
        return True, n_oom, n_gated

    # -- 6-state models (the radius, the corner): P as 21 floats ------------------------------

    def _predict6(self, tau: float) -> None:
        """:meth:`_predict` with the sixth state ``x[5]``: Phi of eq. (3) with a 1 for it (a
        random walk) and ``Q[5, 5] = x5_psd * tau``; 21 floats."""
        t = tau
        x0, x1, x2, x3, x4, x5 = self._x
        (p00, p01, p02, p03, p04, p05, p11, p12, p13, p14, p15,
         p22, p23, p24, p25, p33, p34, p35, p44, p45, p55) = self._p
        self._x = (x0 + t * x1, x1, x2 + t * x3, x3, x4, x5)
        a01 = p01 + t * p11
        a23 = p23 + t * p33
        n00 = p00 + t * p01 + t * a01
        n02 = p02 + t * p12 + t * (p03 + t * p13)
        n22 = p22 + t * p23 + t * a23
        n03 = p03 + t * p13
        n12 = p12 + t * p13
        n04 = p04 + t * p14
        n24 = p24 + t * p34
        n05 = p05 + t * p15
        n25 = p25 + t * p35
        if self._cwna:
            t2 = t * t
            qa, qb = self._qa, self._qb
            n00 += qa * t2 * t / 3.0
            a01 += qa * t2 / 2.0
            p11 += qa * t
            n22 += qb * t2 * t / 3.0
            a23 += qb * t2 / 2.0
            p33 += qb * t
            p44 += self._ql * t
        else:
            q0, q1, q2, q3, q4 = self._qd
            n00 += q0 * t
            p11 += q1 * t
            n22 += q2 * t
            p33 += q3 * t
            p44 += q4 * t
        p55 += self._qr * t
        self._p = (n00, a01, n02, n03, n04, n05, p11, n12, p13, p14, p15,
                   n22, a23, n24, n25, p33, p34, p35, p44, p45, p55)

    def _update6(self, y: list[float]) -> tuple[bool, int, int]:
        """:meth:`_update` with a sixth state (the radius, the corner's orientation): H
        non-zero in columns 0, 2, 4, 5, sequential scalar Joseph updates on 21 floats; the
        posterior sixth state is kept in the model's ``x5_range`` (a projection after the
        update: the radius in ``radius_range``)."""
        X0, _, X2, _, X4, X5 = xp = self._x
        pp = self._p
        self._prior = (xp, pp)
        row_fn = self._row
        k0, k1, k2 = self._k0, self._k1, self._k2
        gate = self._gate
        status = self._status
        hrow = self._hrow
        nus = self._nu
        cand: list[int] = []
        for i, (sx, sy, ca, sa, b1, b2, b3, b4, _rv) in enumerate(self._sensors):
            row = row_fn(X0, X2, X4, X5, sx, sy, ca, sa, b1, b2, b3, b4, k0, k1, k2)
            hrow[i] = row
            yi = y[i]
            if row is None:
                status[i] = MISSING if not -_INF < yi < _INF else OUT_OF_MODEL
                continue
            if not -_INF < yi < _INF:
                status[i] = MISSING
                continue
            status[i] = USED
            nus[i] = yi - row[0]
            cand.append(i)
        if gate is not None and cand:
            (p00, p01, p02, p03, p04, p05, p11, p12, p13, p14, p15,
             p22, p23, p24, p25, p33, p34, p35, p44, p45, p55) = pp
            keep = []
            for i in cand:
                _, a, b, c, hr = hrow[i]
                s = (a * (p00 * a + p02 * b + p04 * c + p05 * hr)
                     + b * (p02 * a + p22 * b + p24 * c + p25 * hr)
                     + c * (p04 * a + p24 * b + p44 * c + p45 * hr)
                     + hr * (p05 * a + p25 * b + p45 * c + p55 * hr) + self._sensors[i][8])
                nu = nus[i]
                if nu * nu > gate * s:
                    status[i] = GATED
                else:
                    keep.append(i)
            cand = keep
        n_oom = status.count(OUT_OF_MODEL)
        n_gated = status.count(GATED)
        if not cand:
            self._nis = math.nan
            self._n_iter = 0
            return False, n_oom, n_gated
        self._n_iter = 1
        x0, x1, x2, x3, x4, x5 = xp
        (p00, p01, p02, p03, p04, p05, p11, p12, p13, p14, p15,
         p22, p23, p24, p25, p33, p34, p35, p44, p45, p55) = pp
        nis = 0.0
        sens = self._sensors
        for i in cand:
            _, a, b, c, hr = hrow[i]
            rv = sens[i][8]
            v = nus[i] - (a * (x0 - X0) + b * (x2 - X2) + c * (x4 - X4) + hr * (x5 - X5))
            # f = P h^T
            f0 = p00 * a + p02 * b + p04 * c + p05 * hr
            f1 = p01 * a + p12 * b + p14 * c + p15 * hr
            f2 = p02 * a + p22 * b + p24 * c + p25 * hr
            f3 = p03 * a + p23 * b + p34 * c + p35 * hr
            f4 = p04 * a + p24 * b + p44 * c + p45 * hr
            f5 = p05 * a + p25 * b + p45 * c + p55 * hr
            s = a * f0 + b * f2 + c * f4 + hr * f5 + rv
            inv = 1.0 / s
            k0 = f0 * inv
            k1 = f1 * inv
            k2 = f2 * inv
            k3 = f3 * inv
            k4 = f4 * inv
            k5 = f5 * inv
            x0 += k0 * v
            x1 += k1 * v
            x2 += k2 * v
            x3 += k3 * v
            x4 += k4 * v
            x5 += k5 * v
            nis += v * v * inv
            # Joseph form, as in the 5-state update: M = P - k f^T (the rows and columns
            # g = M h^T needs), e = r k - M h^T, P' = M + e k^T (upper triangle).
            m00 = p00 - k0 * f0
            m01 = p01 - k0 * f1
            m02 = p02 - k0 * f2
            m03 = p03 - k0 * f3
            m04 = p04 - k0 * f4
            m05 = p05 - k0 * f5
            m10 = p01 - k1 * f0
            m11 = p11 - k1 * f1
            m12 = p12 - k1 * f2
            m13 = p13 - k1 * f3
            m14 = p14 - k1 * f4
            m15 = p15 - k1 * f5
            m20 = p02 - k2 * f0
            m22 = p22 - k2 * f2
            m23 = p23 - k2 * f3
            m24 = p24 - k2 * f4
            m25 = p25 - k2 * f5
            m30 = p03 - k3 * f0
            m32 = p23 - k3 * f2
            m33 = p33 - k3 * f3
            m34 = p34 - k3 * f4
            m35 = p35 - k3 * f5
            m40 = p04 - k4 * f0
            m42 = p24 - k4 * f2
            m44 = p44 - k4 * f4
            m45 = p45 - k4 * f5
            m50 = p05 - k5 * f0
            m52 = p25 - k5 * f2
            m54 = p45 - k5 * f4
            m55 = p55 - k5 * f5
            e0 = rv * k0 - (m00 * a + m02 * b + m04 * c + m05 * hr)
            e1 = rv * k1 - (m10 * a + m12 * b + m14 * c + m15 * hr)
            e2 = rv * k2 - (m20 * a + m22 * b + m24 * c + m25 * hr)
            e3 = rv * k3 - (m30 * a + m32 * b + m34 * c + m35 * hr)
            e4 = rv * k4 - (m40 * a + m42 * b + m44 * c + m45 * hr)
            e5 = rv * k5 - (m50 * a + m52 * b + m54 * c + m55 * hr)
            p00 = m00 + e0 * k0
            p01 = m01 + e0 * k1
            p02 = m02 + e0 * k2
            p03 = m03 + e0 * k3
            p04 = m04 + e0 * k4
            p05 = m05 + e0 * k5
            p11 = m11 + e1 * k1
            p12 = m12 + e1 * k2
            p13 = m13 + e1 * k3
            p14 = m14 + e1 * k4
            p15 = m15 + e1 * k5
            p22 = m22 + e2 * k2
            p23 = m23 + e2 * k3
            p24 = m24 + e2 * k4
            p25 = m25 + e2 * k5
            p33 = m33 + e3 * k3
            p34 = m34 + e3 * k4
            p35 = m35 + e3 * k5
            p44 = m44 + e4 * k4
            p45 = m45 + e4 * k5
            p55 = m55 + e5 * k5
        if self._ivec and math.hypot(x0 - X0, x2 - X2) >= self._iter_above:
            return self._iterated(y, cand, n_oom, n_gated)
        tot = (x0 + x1 + x2 + x3 + x4 + x5 + p00 + p01 + p02 + p03 + p04 + p05 + p11 + p12
               + p13 + p14 + p15 + p22 + p23 + p24 + p25 + p33 + p34 + p35 + p44 + p45 + p55
               + nis)
        if (-_INF < tot < _INF and p00 > 0.0 and p11 > 0.0 and p22 > 0.0 and p33 > 0.0
                and p44 > 0.0 and p55 > 0.0):
            self._x = (x0, x1, x2, x3, x4, min(max(x5, self._r_lo), self._r_hi))
            self._p = (p00, p01, p02, p03, p04, p05, p11, p12, p13, p14, p15,
                       p22, p23, p24, p25, p33, p34, p35, p44, p45, p55)
            self._nis = nis
            return False, n_oom, n_gated
        for i in cand:
            status[i] = REJECTED
        self._nis = math.nan
        self._n_iter = 0
        return True, n_oom, n_gated

    def _measure_used(self, cand: list[int]) -> MeasureFn:
        """``meas(x) -> (h, H)`` of eq. (4) over the sensors ``cand`` (the same arithmetic as
        pass 1 of :meth:`_update`, in Python floats), None when any is out of model at ``x``."""
        row_fn = self._row
        consts = (self._k0, self._k1) if self.n_state == 5 else (self._k0, self._k1, self._k2)
        sens = [self._sensors[i][:8] for i in cand]
        k = len(cand)
        pk = self._pk

        def meas(x: FloatArray) -> tuple[FloatArray, FloatArray] | None:
            xs = (float(x[0]), float(x[2]), float(x[4]), *(float(v) for v in x[5:]))
            hs: list[float] = []
            H = np.zeros((k, pk.n))
            for j, sen in enumerate(sens):
                row = row_fn(*xs, *sen, *consts)
                if row is None:
                    return None
                hs.append(row[0])
                H[j, pk.cols] = row[1:]
            return np.array(hs), H
        return meas

    def _iterated(self, y: list[float], cand: list[int], n_oom: int, n_gated: int
                  ) -> tuple[bool, int, int]:
        """The iterated update (:func:`~.iekf.iterated_update`) over the sensors ``cand``,
        batch-wise in numpy; the same guard and counters as the sequential update."""
        idx = np.array(cand, dtype=np.intp)
        hrow = self._hrow
        rows = np.array([hrow[i] for i in cand])    # (k, 4 or 5): h, dh/dq1, dh/dq2, dh/dlam[, dh/dr]
        pk = self._pk
        H0 = np.zeros((len(cand), pk.n))
        H0[:, pk.cols] = rows[:, 1:]
        xp, pp = self._prior
        with np.errstate(all="ignore"):
            try:
                x, P, nis, n_iter = iterated_update(
                    np.array(xp), _unpack(pp, pk), np.array(y)[idx], self.R_diag[idx], rows[:, 0],
                    H0, self._measure_used(cand), self._iters, self._tol_mm)
                ok = (np.isfinite(x).all() and np.isfinite(P).all()
                      and (np.diag(P) > 0.0).all() and math.isfinite(nis))
            except np.linalg.LinAlgError:
                ok = False
        if ok:
            xt = x.tolist()
            if pk.n == 6:
                xt[5] = min(max(xt[5], self._r_lo), self._r_hi)     # the model's x5_range
            self._x = tuple(xt)
            self._p = tuple(P[pk.iu].tolist())
            self._nis = nis
            self._n_iter = n_iter
            return False, n_oom, n_gated
        for i in cand:
            self._status[i] = REJECTED
        self._nis = math.nan
        self._n_iter = 0
        return True, n_oom, n_gated


def make_ekf(cfg: PsnConfig, fast: bool = True) -> FastEkf | Ekf:
    """The EKF for ``cfg``: :class:`FastEkf` (scalar or numpy path by m) or the reference
    :class:`~.ekf.Ekf`. Both implement :class:`~.ekf.EkfLike`."""
    if fast:
        return FastEkf(cfg)
    return Ekf(cfg)


__all__ = ["GATED", "MISSING", "OUT_OF_MODEL", "REJECTED", "SCALAR_MAX_M", "USED", "FastEkf",
           "StepOut", "make_ekf"]

