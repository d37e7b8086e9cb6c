"""The paper's extended Kalman filter, eqs. (3) to (5), with a Joseph-form covariance update.

State ``x = [q1, q1_dot, q2, q2_dot, lambda]`` in the gripper frame (mm, mm/s, dimensionless),
with a sixth entry for the object models that have one (the radius, mm; the corner's
orientation, rad: :mod:`psn_daemon.model.objects`, chosen by ``object.model`` or ``model=``).
Measurements ``y`` are the calibrated sensor signals in mV, one per sensor, NaN where a sensor
has no sample this step. Names follow filterpy: ``x, P, Q, R, H, K, S``.

Per step, a sensor can be left out of the update for three reasons, each counted:
- *missing*: no sample (NaN);
- *out of model*: the predicted geometry is outside the model's domain (for the cylinder,
  eq. (1)/(2)'s: |u| >= r or d + beta4 <= 0), so h and H are undefined there;
- *gated*: its squared Mahalanobis distance ``nu_i² / S_ii`` exceeds the configured gate.

With ``filter.update.iterations > 1`` the update is the iterated EKF of Bell & Cathey (1993)
(:mod:`psn_daemon.estimation.iekf`): Gauss–Newton on the MAP cost, relinearising h at each
iterate, with step halving; the sensors used are still chosen at the prior. It runs only when
the plain eq. (5) step moves (q1, q2) by at least ``filter.update.iterate_above_mm``; smaller
steps (steady state) are eq. (5) exactly, as with 1 (the default).

Non-finite signals (NaN, ±inf) count as *missing*. No NaN or inf ever reaches ``x`` or ``P``:
an update whose result would be non-finite (or have a non-positive variance), e.g. from a
garbage signal of 1e300 mV, is *rejected* (the prior is kept, ``n_rejected`` counts it). A gap in
board time longer than ``filter.max_gap_s`` re-initialises the filter (``n_resets`` counts it).

:mod:`psn_daemon.estimation.fast_ekf` implements the same filter faster; this module is the
reference it is tested against.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.iekf import MeasureFn, iterated_update, wants_iteration
from psn_daemon.estimation.tuning import process_noise, transition
from psn_daemon.model.measurement import Measurement, SensorArray, measure
from psn_daemon.model.objects import Cylinder, ObjectModel, object_model

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class StepResult:
    """Everything one EKF step produced. Arrays are copies owned by the result.

    ``innovation`` and ``h_pred`` have one entry per sensor (NaN where not used); ``S`` is the
    innovation covariance of the used sensors only, in the order of ``np.flatnonzero(used)``.
    ``nis`` is ``nu^T S^-1 nu`` over the used sensors (NaN when none was used).
    ``reinit`` is True when the filter (re-)started from ``x0, P0`` at this sample (first
    sample, after :meth:`Ekf.reset` or after a gap longer than ``max_gap_s``); ``rejected`` is
    True when the update was discarded because it would have made x or P non-finite.
    ``iterations`` is the number of linearisations of h the update used (1 for the plain EKF,
    up to ``filter.update.iterations`` for the IEKF, 0 when no sensor was used).
    """

    t: float
    tau: float
    x: FloatArray
    P: FloatArray
    x_prior: FloatArray
    P_prior: FloatArray
    h_pred: FloatArray
    innovation: FloatArray
    S: FloatArray
    nis: float
    used: BoolArray
    missing: BoolArray
    out_of_model: BoolArray
    gated: BoolArray
    reinit: bool = False
    rejected: bool = False
    iterations: int = 0

    @property
    def n_used(self) -> int:
        return int(self.used.sum())


#: Per-sensor status codes of :attr:`StepOut.status`. REJECTED: in model and in gate, but the
#: whole update was discarded by the guard (it would have made x or P non-finite).
USED, MISSING, OUT_OF_MODEL, GATED, REJECTED = 0, 1, 2, 3, 4


class StepOut:
    """Mutable per-step output reused by ``step_into`` of both EKFs (no StepResult per step).

    ``x`` (n,) and ``P`` (n, n) are filled in place (``n_state``: 5, or 6 for a filter of the
    estimated-radius model); ``status`` (m,) holds a code per sensor:
    ``USED``, ``MISSING``, ``OUT_OF_MODEL``, ``GATED`` or ``REJECTED``. Scalars as in
    :class:`~.ekf.StepResult`; the ``n_*`` are this step's counts; ``iterations`` the update's
    linearisations (as :attr:`StepResult.iterations`).

    With ``detail=True`` ``step_into`` also fills, per sensor (m,), ``h_pred``: the predicted
    measurement h at the prior, mV (NaN where out of model), and ``innovation``: ``y - h`` at
    the prior, mV, for the used sensors (NaN elsewhere), as in :class:`StepResult`; without it
    both are None and cost nothing.
    """

    __slots__ = ("P", "h_pred", "innovation", "iterations", "n_gated", "n_missing",
                 "n_out_of_model", "n_used", "nis", "reinit", "rejected", "status", "t", "tau",
                 "x")

    def __init__(self, m: int, detail: bool = False, n_state: int = 5) -> None:
        self.h_pred: FloatArray | None = np.full(m, math.nan) if detail else None
        self.innovation: FloatArray | None = np.full(m, math.nan) if detail else None
        self.x = np.zeros(n_state)
        self.P = np.zeros((n_state, n_state))
        self.status = np.zeros(m, dtype=np.int8)
        self.t = math.nan
        self.tau = 0.0
        self.nis = math.nan
        self.n_used = self.n_missing = self.n_out_of_model = self.n_gated = 0
        self.reinit = self.rejected = False
        self.iterations = 0


class EkfLike(Protocol):
    """What the daemon relies on; :class:`Ekf` and :class:`~psn_daemon.estimation.fast_ekf.FastEkf`
    both provide it, with identical results (to rounding) and identical counters."""

    m: int
    n_out_of_model: int
    n_gated: int
    n_steps: int
    n_rejected: int
    n_resets: int

    @property
    def x(self) -> FloatArray: ...

    @property
    def P(self) -> FloatArray: ...

    def step(self, t: float, y: FloatArray) -> StepResult: ...

    def step_into(self, t: float, y: FloatArray, out: StepOut) -> StepOut: ...

    def reset(self, x0: FloatArray | None = None, P0: FloatArray | None = None) -> None: ...


def is_sane(x: FloatArray, P: FloatArray) -> bool:
    """True when ``x`` and ``P`` are finite and P's diagonal is positive (the update guard)."""
    return bool(np.isfinite(x).all() and np.isfinite(P).all() and (np.diag(P) > 0.0).all())


class Ekf:
    """EKF of Petryk & Buehler, eqs. (3)–(5), driven by sample timestamps.

    Call :meth:`step` with each sample's board time (s) and signals (mV). The first call only
    sets the time origin and updates from the initial state; later calls predict over
    ``tau = t - t_prev`` first, so a dropped frame is a longer prediction.
    """

    def __init__(self, cfg: PsnConfig, model: ObjectModel | None = None) -> None:
        self.cfg = cfg
        #: the object model (default: the one the config names; the fixed cylinder unless
        #: it names another), and the state's length (5, or 6 with the radius)
        self.model: ObjectModel = object_model(cfg) if model is None else model
        self.n_state = self.model.n_state
        self.sensors = SensorArray.from_config(cfg)
        self._fixed_cyl = isinstance(self.model, Cylinder) and \
            self.model.radius == self.sensors.radius
        self.m = self.sensors.m
        self.R_diag = cfg.r_diag()
        self.gate = cfg.filter.gate_mahalanobis2
        self.iterations = cfg.filter.update_iterations
        self.tol_mm = cfg.filter.update_tol_mm
        self.iterate_above_mm = cfg.filter.update_iterate_above_mm
        self.n_out_of_model = 0
        self.n_gated = 0
        self.n_steps = 0
        self.n_rejected = 0
        self.n_resets = 0
        # Without filter.x0 the state stays NaN until reset(x0=...); stepping it is an error.
        self.reset(x0=np.full(self.n_state, math.nan) if cfg.filter.x0 is None else None)

    # -- state --------------------------------------------------------------------------------

    def reset(self, x0: FloatArray | None = None, P0: FloatArray | None = None) -> None:
        """Return to the configured (or given) initial state and forget the time origin.

        :raises ConfigError: no ``x0`` given and the config has no ``filter.x0``.
        """
        f = self.cfg.filter
        self.x = np.array(f.start_state() if x0 is None else x0, dtype=float)
        self.P = np.diag(f.p0).astype(float) if P0 is None else np.array(P0, dtype=float)
        if self.n_state == 6:
            x6, self.P = _extend(tuple(self.x.tolist()), self.P, self.model)
            self.x = np.array(x6)
        self.t: float | None = None

    # -- eqs. (3) and (5) -------------------------------------------------------------------

    def predict(self, tau: float) -> None:
        """Eq. (5), prediction: ``x = Phi x``, ``P = Phi P Phi^T + Q(tau)``."""
        Phi = transition(tau)
        Q = process_noise(self.cfg.filter.process_noise, tau)
        if self.n_state == 6:
            # the sixth state (radius, orientation): a random walk of the model's x5_psd
            Phi = np.pad(Phi, ((0, 1), (0, 1)))
            Phi[5, 5] = 1.0
            Q = np.pad(Q, ((0, 1), (0, 1)))
            Q[5, 5] = self.model.x5_psd * tau                     # type: ignore[attr-defined]
        self.x = Phi @ self.x
        P = Phi @ self.P @ Phi.T + Q
        self.P = 0.5 * (P + P.T)

    def update(self, y: FloatArray, *, t: float = math.nan, tau: float = 0.0,
               x_prior: FloatArray | None = None, P_prior: FloatArray | None = None) -> StepResult:
        """Eq. (5), update, over the sensors that have a sample and are in model and in gate.

        ``K = P H^T (H P H^T + R)^-1``, ``x += K (y - h(x))`` and the Joseph form
        ``P = (I - K H) P (I - K H)^T + K R K^T``. With ``filter.update.iterations > 1`` and a
        step that moves (q1, q2) by at least ``update_iterate_above_mm``, the iterated update
        of :func:`~psn_daemon.estimation.iekf.iterated_update` from the prior instead (same
        sensors, same NIS at the prior; x and P from the relinearised Gauss–Newton iterates).
        """
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.shape != (self.m,):
            raise ValueError(f"expected {self.m} signals, got shape {y.shape}")
        x_prior = self.x.copy() if x_prior is None else x_prior
        P_prior = self.P.copy() if P_prior is None else P_prior
        meas = self._measure(self.x)
        missing = ~np.isfinite(y)      # NaN is "no sample"; ±inf is garbage, treated alike
        out_of_model = ~missing & ~meas.valid
        cand = ~missing & meas.valid
        nu_all = np.where(cand, y - meas.h, np.nan)
        gated = np.zeros(self.m, dtype=bool)
        if self.gate is not None and cand.any():
            with np.errstate(all="ignore"):
                s_ii = np.einsum("ij,jk,ik->i", meas.H, self.P, meas.H) + self.R_diag
                gated = cand & (nu_all * nu_all > self.gate * s_ii)
        used = cand & ~gated
        idx = np.flatnonzero(used)
        self.n_out_of_model += int(out_of_model.sum())
        self.n_gated += int(gated.sum())
        self.n_steps += 1
        rejected = False
        S = np.zeros((0, 0))
        nis = math.nan
        n_iter = 0
        if idx.size:
            n_iter = 1
            H = meas.H[idx]
            nu = nu_all[idx]
            R = np.diag(self.R_diag[idx])
            with np.errstate(all="ignore"):
                PHt = self.P @ H.T
                S = H @ PHt + R
                S = 0.5 * (S + S.T)
                try:
                    # K = P H^T S^-1, by solving S K^T = H P (S is symmetric) rather than
                    # inverting.
                    K = np.linalg.solve(S, PHt.T).T
                    dx = K @ nu
                    x_new = self.x + dx
                    IKH = np.eye(self.n_state) - K @ H
                    P = IKH @ self.P @ IKH.T + K @ R @ K.T
                    P = 0.5 * (P + P.T)
                    nis = float(nu @ np.linalg.solve(S, nu))
                    if self.iterations > 1 and wants_iteration(
                            float(dx[0]), float(dx[2]), self.iterate_above_mm):
                        # A large plain step: iterate, from the prior again.
                        x_new, P, nis, n_iter = iterated_update(
                            self.x, self.P, y[idx], self.R_diag[idx], meas.h[idx], H,
                            self._measure_fn(idx), self.iterations, self.tol_mm)
                except np.linalg.LinAlgError:
                    x_new, P = self.x, np.full((self.n_state, self.n_state), np.nan)
            if is_sane(x_new, P) and math.isfinite(nis):
                if self.n_state == 6:
                    # the sixth state kept in the model's range (a projection after the update)
                    lo, hi = self.model.x5_range                      # type: ignore[attr-defined]
                    x_new = x_new.copy()
                    x_new[5] = min(max(float(x_new[5]), lo), hi)
                self.x, self.P = x_new, P
            else:
                rejected = True
                self.n_rejected += 1
                used = np.zeros(self.m, dtype=bool)
                S = np.zeros((0, 0))
                nis = math.nan
                n_iter = 0
        innovation = np.where(used, nu_all, np.nan)
        return StepResult(t=t, tau=tau, x=self.x.copy(), P=self.P.copy(), x_prior=x_prior,
                          P_prior=P_prior, h_pred=np.where(meas.valid, meas.h, np.nan),
                          innovation=innovation, S=S, nis=nis, used=used, missing=missing,
                          out_of_model=out_of_model, gated=gated, rejected=rejected,
                          iterations=n_iter)

    def _measure_fn(self, idx: NDArray[np.intp]) -> MeasureFn:
        """h (mV) and H of eq. (4) over the sensors ``idx`` at a state; None if any is out of
        model there (for the iterated update)."""
        def meas(x: FloatArray) -> tuple[FloatArray, FloatArray] | None:
            mm = self._measure(x)
            if not mm.valid[idx].all():
                return None
            return mm.h[idx], mm.H[idx]
        return meas

    def _measure(self, x: FloatArray) -> Measurement:
        """h and H at ``x``: the paper's cylinder through :func:`~psn_daemon.model.measurement.measure`
        (the config's radius), any other model through its own ``measure``."""
        if self._fixed_cyl:
            return measure(x, self.sensors)
        return self.model.measure(x, self.sensors)

    def step(self, t: float, y: FloatArray) -> StepResult:
        """One sample: predict from the previous sample's time to ``t`` (s), then update.

        ``tau = t - t_prev`` may vary from step to step (a dropped frame is a longer
        prediction); ``tau > max_gap_s`` re-initialises the filter instead.

        :raises ValueError: when ``t`` is not finite or earlier than the previous sample.
        :raises ConfigError: the filter was never started (no ``filter.x0``, no ``reset(x0)``).
        """
        tau = _step_tau(self.t, t, self.cfg.filter.max_gap_s)
        reinit = self.t is None or tau < 0.0
        if self.t is None and np.isnan(self.x).all():
            self.cfg.filter.start_state()      # never started: the error says how to start it
        if tau < 0.0:
            self.reset()
            self.n_resets += 1
            tau = 0.0
        elif tau > 0.0:
            self.predict(tau)
        self.t = t
        res = self.update(y, t=t, tau=tau)
        if reinit:
            res = dataclasses.replace(res, reinit=True)
        return res


    def step_into(self, t: float, y: FloatArray, out: StepOut) -> StepOut:
        """:meth:`step`, with the result copied into ``out`` (same interface as the fast EKF)."""
        r = self.step(t, y)
        out.x[:] = r.x
        out.P[:] = r.P
        st = out.status
        st[:] = OUT_OF_MODEL
        st[r.used] = USED
        st[r.missing] = MISSING
        st[r.gated] = GATED
        if r.rejected:
            st[~(r.missing | r.out_of_model | r.gated)] = REJECTED
        out.t, out.tau, out.nis, out.reinit, out.rejected = t, r.tau, r.nis, r.reinit, r.rejected
        out.n_used = int(r.used.sum())
        out.n_missing = int(r.missing.sum())
        out.n_out_of_model = int(r.out_of_model.sum())
        out.n_gated = int(r.gated.sum())
        out.iterations = r.iterations
        if out.h_pred is not None:
            out.h_pred[:] = r.h_pred
        if out.innovation is not None:
            out.innovation[:] = r.innovation
        return out


def _extend(x: tuple[float, ...], P: FloatArray | tuple[float, ...], model: ObjectModel
            ) -> tuple[tuple[float, ...], FloatArray]:
    """A start for a 6-state model from a 5-state one: ``x`` gains the model's start of its
    sixth state (``x5_start``), ``P`` (a 5×5 matrix, or a diagonal of 5) its prior variance
    (``x5_sigma²``) with no correlation; 6-state starts pass through (a diagonal of 6 becomes
    its matrix)."""
    Pa = np.asarray(P, dtype=float)
    if Pa.ndim == 1:
        Pa = np.diag(Pa)
    if len(x) == 5:
        x = (*x, model.x5_start)                     # type: ignore[attr-defined]
    if Pa.shape == (5, 5):
        P6 = np.zeros((6, 6))
        P6[:5, :5] = Pa
        P6[5, 5] = model.x5_sigma ** 2               # type: ignore[attr-defined]
        Pa = P6
    if len(x) != 6 or Pa.shape != (6, 6):
        raise ValueError(f"a 6-state start needs x of 5 or 6 and P of 5x5 or 6x6, got {len(x)} "
                         f"and {Pa.shape}")
    return x, Pa


def _step_tau(t_prev: float | None, t: float, max_gap_s: float) -> float:
    """The prediction interval to ``t`` (s): 0 at the first sample, -1 for "gap: re-initialise"."""
    if not math.isfinite(t):
        raise ValueError(f"sample time must be finite, got {t!r}")
    if t_prev is None:
        return 0.0
    tau = t - t_prev
    if tau < 0.0:
        raise ValueError(f"time went backwards: {t} s after {t_prev} s")
    return -1.0 if tau > max_gap_s else tau
