"""Offline runs: a simulated world sampled at the filter rate, fed straight into the EKF.

No serial link and no board electronics: ``World.sample`` (true response, 1 mV noise, ADC
quantisation) at ``rate_hz`` goes into ``Ekf.step``, and every step's truth and estimate are
kept as arrays, so a run can be scored, plotted or logged elsewhere (rerun, CSV) alike.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.loader import PAPER_Q_PER_STEP, PAPER_R, PAPER_STEP_RATE_HZ
from psn_daemon.config.types import N_STATE, STATE_NAMES, ProcessNoise, PsnConfig
from psn_daemon.estimation.ekf import Ekf
from psn_daemon.estimation.fast_ekf import FastEkf, StepOut
from psn_daemon.sim.world import World

FloatArray = NDArray[np.float64]
TUNINGS = ("default", "paper")


@dataclass(frozen=True, eq=False)
class RunResult:
    """Time series of one offline run, one row per filter step (shape (n,) or (n, k)).

    :param t: board time, s.
    :param truth: true state ``[q1, q1_dot, q2, q2_dot, lambda]`` (mm, mm/s, -), (n, 5).
    :param estimate: the EKF's posterior state, same units, (n, 5).
    :param sigma: square roots of the posterior covariance's diagonal, same units, (n, 5).
    :param y: the samples fed to the filter, mV, (n, m).
    :param nis: normalised innovation squared per step (NaN when no sensor was used).
    :param n_used: sensors used per step.
    """

    scenario: str
    tuning: str
    t: FloatArray
    truth: FloatArray
    estimate: FloatArray
    sigma: FloatArray
    y: FloatArray
    nis: FloatArray
    n_used: NDArray[np.int_]
    sensor_names: tuple[str, ...]

    @property
    def error(self) -> FloatArray:
        """Estimate minus truth, (n, 5)."""
        return self.estimate - self.truth

    @property
    def position_error(self) -> FloatArray:
        """Euclidean distance between estimated and true centre, mm, (n,)."""
        e = self.error
        return np.hypot(e[:, 0], e[:, 2])

    def columns(self) -> dict[str, FloatArray]:
        """Named 1-D series (for loggers): ``t``, ``true_<state>``, ``est_<state>``, ``y_<sensor>``."""
        out: dict[str, FloatArray] = {"t": self.t}
        for k, name in enumerate(STATE_NAMES):
            out[f"true_{name}"] = self.truth[:, k]
            out[f"est_{name}"] = self.estimate[:, k]
            out[f"sigma_{name}"] = self.sigma[:, k]
        for i, name in enumerate(self.sensor_names):
            out[f"y_{name}"] = self.y[:, i]
        out["nis"] = self.nis
        return out


def with_tuning(cfg: PsnConfig, tuning: str) -> PsnConfig:
    """The config with its filter tuning: ``default`` (as configured) or ``paper`` (Sec. 3:
    Q = diag(1, 2, 0.1, 0.5, 0.001) per step at 1 kHz, R = I mV², no gate, and the paper's
    plain EKF update, eq. (5), i.e. ``update.iterations = 1``; x0, P0 kept)."""
    if tuning == "default":
        return cfg
    if tuning != "paper":
        raise ValueError(f"unknown tuning {tuning!r}; expected one of {', '.join(TUNINGS)}")
    q = ProcessNoise(model="per_step", per_step=PAPER_Q_PER_STEP, step_rate_hz=PAPER_STEP_RATE_HZ)
    filt = dataclasses.replace(cfg.filter, process_noise=q, r=(PAPER_R,) * len(cfg.sensors),
                               gate_mahalanobis2=None, preset="paper", update_iterations=1)
    return dataclasses.replace(cfg, filter=filt)


def run_offline(world: World, cfg: PsnConfig, *, x0: FloatArray | None = None,
                duration_s: float | None = None, rate_hz: float | None = None,
                seed: int | None = None, tuning: str = "default", fast: bool = True) -> RunResult:
    """Sample ``world`` at ``rate_hz`` (default the config's) for ``duration_s`` (default the
    scenario's) and run the EKF over it from ``x0`` (default the config's ``filter.x0``).

    All sensors are sampled at the step's instant (offline there is no multiplexing skew).
    The noise comes from ``numpy.random.default_rng(seed)``, seed defaulting to the scenario's,
    so a run is reproducible. ``fast`` runs :class:`~psn_daemon.estimation.fast_ekf.FastEkf`
    (the same filter, quicker; docs/benchmarks.md), otherwise the reference :class:`Ekf`.
    """
    cfg_t = with_tuning(cfg, tuning)
    rate = cfg_t.filter.rate_hz if rate_hz is None else rate_hz
    dur = world.duration_s if duration_s is None else duration_s
    n = round(dur * rate) + 1
    t = np.arange(n) / rate
    rng = np.random.default_rng(world.scenario.seed if seed is None else seed)
    y = world.sample(t[:, None], rng)
    truth = world.object_state(t).as_vector()
    est = np.empty((n, N_STATE))
    var = np.empty((n, N_STATE))
    nis = np.empty(n)
    used = np.empty(n, dtype=int)
    x0a = None if x0 is None else np.asarray(x0, dtype=float)
    if fast:
        fekf = FastEkf(cfg_t)
        fekf.reset(x0=x0a)
        out = StepOut(world.m)
        for k in range(n):
            fekf.step_into(float(t[k]), y[k], out)
            est[k] = out.x
            var[k] = np.diag(out.P)
            nis[k] = out.nis
            used[k] = out.n_used
    else:
        ekf = Ekf(cfg_t)
        ekf.reset(x0=x0a)
        for k in range(n):
            r = ekf.step(float(t[k]), y[k])
            est[k] = r.x
            var[k] = np.diag(r.P)
            nis[k] = r.nis
            used[k] = r.n_used
    sig = np.sqrt(var)
    return RunResult(scenario=world.scenario.name, tuning=tuning, t=t, truth=truth, estimate=est,
                     sigma=sig, y=y, nis=nis, n_used=used, sensor_names=world.sensor_names)
