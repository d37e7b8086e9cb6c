"""The paper's extended Kalman filter, eqs. (3) to (5), with a Joseph-form covariance update.

State ``x = [q1, q1_dot, q2, q2_dot, lambda]`` in the gripper frame (mm, mm/s, dimensionless).
Measurements ``y`` are the calibrated sensor signals in mV, one per sensor, NaN where a sensor
has no sample this step. Names follow filterpy: ``x, P, Q, R, H, K, S``.

Per step, a sensor can be left out of the update for three reasons, each counted:
- *missing*: no sample (NaN);
- *out of model*: the predicted geometry is outside eq. (1)/(2)'s domain (|u| >= r or
  d + beta4 <= 0), so h and H are undefined there;
- *gated*: its squared Mahalanobis distance ``nu_i² / S_ii`` exceeds the configured gate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.tuning import process_noise, transition
from psn_daemon.model.measurement import SensorArray, measure

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class StepResult:
    """Everything one EKF step produced. Arrays are copies owned by the result.

    ``innovation`` and ``h_pred`` have one entry per sensor (NaN where not used); ``S`` is the
    innovation covariance of the used sensors only, in the order of ``np.flatnonzero(used)``.
    ``nis`` is ``nu^T S^-1 nu`` over the used sensors (NaN when none was used).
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

    @property
    def n_used(self) -> int:
        return int(self.used.sum())


class Ekf:
    """EKF of Petryk & Buehler, eqs. (3)–(5), driven by sample timestamps.

    Call :meth:`step` with each sample's board time (s) and signals (mV). The first call only
    sets the time origin and updates from the initial state; later calls predict over
    ``tau = t - t_prev`` first, so a dropped frame is a longer prediction.
    """

    def __init__(self, cfg: PsnConfig) -> None:
        self.cfg = cfg
        self.sensors = SensorArray.from_config(cfg)
        self.m = self.sensors.m
        self.R_diag = cfg.r_diag()
        self.gate = cfg.filter.gate_mahalanobis2
        self.n_out_of_model = 0
        self.n_gated = 0
        self.n_steps = 0
        self.reset()

    # -- state --------------------------------------------------------------------------------

    def reset(self, x0: FloatArray | None = None, P0: FloatArray | None = None) -> None:
        """Return to the configured (or given) initial state and forget the time origin."""
        f = self.cfg.filter
        self.x = np.array(f.x0 if x0 is None else x0, dtype=float)
        self.P = np.diag(f.p0).astype(float) if P0 is None else np.array(P0, dtype=float)
        self.t: float | None = None

    # -- eqs. (3) and (5) -------------------------------------------------------------------

    def predict(self, tau: float) -> None:
        """Eq. (5), prediction: ``x = Phi x``, ``P = Phi P Phi^T + Q(tau)``."""
        Phi = transition(tau)
        self.x = Phi @ self.x
        P = Phi @ self.P @ Phi.T + process_noise(self.cfg.filter.process_noise, tau)
        self.P = 0.5 * (P + P.T)

    def update(self, y: FloatArray, *, t: float = math.nan, tau: float = 0.0,
               x_prior: FloatArray | None = None, P_prior: FloatArray | None = None) -> StepResult:
        """Eq. (5), update, over the sensors that have a sample and are in model and in gate.

        ``K = P H^T (H P H^T + R)^-1``, ``x += K (y - h(x))`` and the Joseph form
        ``P = (I - K H) P (I - K H)^T + K R K^T``.
        """
        y = np.asarray(y, dtype=float)
        if y.shape != (self.m,):
            raise ValueError(f"expected {self.m} signals, got shape {y.shape}")
        x_prior = self.x.copy() if x_prior is None else x_prior
        P_prior = self.P.copy() if P_prior is None else P_prior
        meas = measure(self.x, self.sensors)
        missing = ~np.isfinite(y)
        out_of_model = ~missing & ~meas.valid
        cand = ~missing & meas.valid
        nu_all = np.where(cand, y - meas.h, np.nan)
        gated = np.zeros(self.m, dtype=bool)
        if self.gate is not None and cand.any():
            s_ii = np.einsum("ij,jk,ik->i", meas.H, self.P, meas.H) + self.R_diag
            with np.errstate(invalid="ignore"):
                gated = cand & (nu_all * nu_all > self.gate * s_ii)
        used = cand & ~gated
        idx = np.flatnonzero(used)
        self.n_out_of_model += int(out_of_model.sum())
        self.n_gated += int(gated.sum())
        self.n_steps += 1
        if idx.size:
            H = meas.H[idx]
            nu = nu_all[idx]
            R = np.diag(self.R_diag[idx])
            PHt = self.P @ H.T
            S = H @ PHt + R
            S = 0.5 * (S + S.T)
            # K = P H^T S^-1, by solving S K^T = H P (S is symmetric) rather than inverting.
            K = np.linalg.solve(S, PHt.T).T
            self.x = self.x + K @ nu
            IKH = np.eye(5) - K @ H
            P = IKH @ self.P @ IKH.T + K @ R @ K.T
            self.P = 0.5 * (P + P.T)
            nis = float(nu @ np.linalg.solve(S, nu))
        else:
            S = np.zeros((0, 0))
            nis = math.nan
        innovation = np.where(used, nu_all, np.nan)
        return StepResult(t=t, tau=tau, x=self.x.copy(), P=self.P.copy(), x_prior=x_prior,
                          P_prior=P_prior, h_pred=np.where(meas.valid, meas.h, np.nan),
                          innovation=innovation, S=S, nis=nis, used=used, missing=missing,
                          out_of_model=out_of_model, gated=gated)

    def step(self, t: float, y: FloatArray) -> StepResult:
        """One sample: predict from the previous sample's time to ``t`` (s), then update."""
        if self.t is None:
            tau = 0.0
        else:
            tau = t - self.t
            if not tau >= 0.0:
                raise ValueError(f"time went backwards: {t} s after {self.t} s")
            if tau > 0.0:
                self.predict(tau)
        self.t = t
        return self.update(y, t=t, tau=tau)
