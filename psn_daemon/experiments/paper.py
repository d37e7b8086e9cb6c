"""The paper's experiments (Sec. 4.1-4.3) in simulation, scored against its figures.

Each experiment is a shipped scenario (``config/scenarios/paper_4_*.yaml``), an initial filter
state far from the truth, and a list of metrics, each with the paper's figure (or the bound we
read from it) and a pass/fail check. :func:`run_experiment` returns the run's time series
(:class:`~psn_daemon.experiments.runner.RunResult`) with its scored metrics, so callers can
print, plot or log them. No I/O here except reading the scenario and config files.

Definitions (all errors are estimate minus truth; "position error" is the Euclidean distance
between the estimated and the true centre, mm):

- *convergence time* to a bound: the first time after which the error stays below the bound
  for the rest of the window (inf if it never does).
- 4.1: the filter starts 21 mm and 25 mm off (and lambda 40 % low). Scored over the second half
  of the run: max position error, max relative lambda error, RMS speed error.
- 4.2: lateral and range errors while black are scored from 5 s to 10 s (after the first
  convergence); after the step, the lambda reconvergence time (to 5 %) and the max position
  error over the last 5 s.
- 4.3: RMS position error from the convergence time (to 2 mm) to the end.

``supervised=True`` runs the same experiment through the supervisor
(:class:`~psn_daemon.estimation.supervisor.Supervisor`, with the experiment's initial state as
its ``filter.x0`` prior) instead of the bare EKF, and scores what it publishes, so the bounds
are checked with the supervisor starting the filter.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.loader import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.experiments.runner import RunResult, run_offline
from psn_daemon.sim.scenario import load_scenario
from psn_daemon.sim.world import World

FloatArray = NDArray[np.float64]
SCENARIO_DIR = Path(__file__).resolve().parents[2] / "config" / "scenarios"


@dataclass(frozen=True)
class Metric:
    """One scored figure: ``value`` against ``bound`` (pass when ``value <= bound``)."""

    name: str
    paper: str
    value: float
    bound: float
    unit: str

    @property
    def passed(self) -> bool:
        return bool(self.value <= self.bound)


@dataclass(frozen=True, eq=False)
class ExperimentResult:
    key: str
    title: str
    run: RunResult
    metrics: tuple[Metric, ...]

    @property
    def passed(self) -> bool:
        return all(m.passed for m in self.metrics)


@dataclass(frozen=True)
class Experiment:
    """A paper experiment: scenario file, initial filter state ``x0`` and its scorer."""

    key: str
    title: str
    scenario: str
    x0: tuple[float, float, float, float, float]
    score: Callable[[RunResult, float], tuple[Metric, ...]]


def convergence_time(t: FloatArray, err: FloatArray, bound: float, t_from: float = 0.0,
                     t_to: float = math.inf) -> float:
    """First time in ``[t_from, t_to)`` after which ``|err| < bound`` holds to ``t_to`` (s)."""
    sel = (t >= t_from) & (t < t_to)
    ts, es = t[sel], np.abs(err[sel])
    if ts.size == 0:
        return math.inf
    bad = np.flatnonzero(~(es < bound))
    if bad.size == 0:
        return float(ts[0])
    if bad[-1] + 1 >= ts.size:
        return math.inf
    return float(ts[bad[-1] + 1])


def _window(r: RunResult, t0: float, t1: float = math.inf) -> NDArray[np.bool_]:
    return (r.t >= t0) & (r.t < t1)


def _rel_lam_err(r: RunResult) -> FloatArray:
    return r.error[:, 4] / r.truth[:, 4]


def score_4_1(r: RunResult, duration: float) -> tuple[Metric, ...]:
    half = _window(r, duration / 2)
    pe = r.position_error
    speed_err = np.hypot(r.error[half, 1], r.error[half, 3])
    return (
        Metric("convergence time, position error < 0.5 mm", "not given",
               convergence_time(r.t, pe, 0.5), duration / 2, "s"),
        Metric("max position error, 2nd half", "< 0.5 mm", float(pe[half].max()), 0.5, "mm"),
        Metric("max lambda error, 2nd half", "'accurately'", float(np.abs(_rel_lam_err(r)[half]).max())
               * 100, 5.0, "%"),
        Metric("RMS velocity error, 2nd half", "'converged to zero'",
               float(np.sqrt(np.mean(speed_err**2))), 5.0, "mm/s"),
    )


def score_4_2(r: RunResult, duration: float, t_step: float = 10.0) -> tuple[Metric, ...]:
    black = _window(r, 5.0, t_step)
    late = _window(r, duration - 5.0)
    pe = r.position_error
    lam_rel = _rel_lam_err(r)
    return (
        Metric("convergence time while black, position error < 2 mm", "'quickly'",
               convergence_time(r.t, pe, 2.0, 0.0, t_step), 5.0, "s"),
        Metric("max lateral (q1) error while black, 5-10 s", "submillimetre",
               float(np.abs(r.error[black, 0]).max()), 1.0, "mm"),
        Metric("max range (q2) error while black, 5-10 s", "2 mm", float(np.abs(r.error[black, 2]).max()),
               2.0, "mm"),
        Metric("lambda reconvergence after the step (to 5 %)", "'converged quickly'",
               convergence_time(r.t, lam_rel, 0.05, t_step) - t_step, 5.0, "s"),
        Metric("position reconvergence after the step (< 0.5 mm)", "'after some transients'",
               convergence_time(r.t, pe, 0.5, t_step) - t_step, 5.0, "s"),
        Metric("max position error, last 5 s (white)", "better than black", float(pe[late].max()), 0.5,
               "mm"),
        Metric("max lambda error, last 5 s (white)", "-", float(np.abs(lam_rel[late]).max()) * 100, 5.0, "%"),
    )


def score_4_3(r: RunResult, duration: float) -> tuple[Metric, ...]:
    pe = r.position_error
    tc = convergence_time(r.t, pe, 2.0)
    after = _window(r, tc) if math.isfinite(tc) else np.zeros(r.t.shape, dtype=bool)
    rms = float(np.sqrt(np.mean(pe[after] ** 2))) if after.any() else math.inf
    lam_rms = (float(np.sqrt(np.mean(_rel_lam_err(r)[after] ** 2))) * 100 if after.any() else math.inf)
    return (
        Metric("convergence time, position error < 2 mm", "'once the initial errors were overcome'",
               tc, duration / 2, "s"),
        Metric("RMS position error after convergence", "'estimated faithfully' (bound 1 mm)", rms, 1.0, "mm"),
        Metric("RMS lambda error after convergence", "'estimated faithfully'", lam_rms, 5.0, "%"),
    )


EXPERIMENTS: dict[str, Experiment] = {
    "4.1": Experiment("4.1", "Position estimation (stationary object, Fig. 4)",
                      "paper_4_1_stationary.yaml", (-16.0, 0.0, 95.0, 0.0, 0.6), score_4_1),
    "4.2": Experiment("4.2", "Reflectance gain estimation (black to white at 10 s, Fig. 5)",
                      "paper_4_2_black_white.yaml", (10.0, 0.0, 90.0, 0.0, 1.0), score_4_2),
    "4.3": Experiment("4.3", "Full state estimation (sinusoidal approach, Fig. 6)",
                      "paper_4_3_sinusoid.yaml", (-10.0, 0.0, 120.0, 0.0, 1.0), score_4_3),
}


def run_experiment(key: str, *, tuning: str = "default", cfg: PsnConfig | None = None,
                   duration_s: float | None = None, seed: int | None = None,
                   scenario_dir: Path = SCENARIO_DIR, supervised: bool = False) -> ExperimentResult:
    """Run experiment ``key`` ("4.1", "4.2", "4.3") offline and score it.

    ``cfg`` defaults to the scenario's config; ``tuning`` is ``default`` (the config's filter)
    or ``paper`` (Sec. 3's Q and R); ``duration_s`` shortens the run (the scorers adapt their
    windows to it, except 4.2's step at 10 s, which needs more than 15 s). ``supervised``: through
    the supervisor (module docstring), with the default tuning; the run's tuning reads
    ``supervised``.
    """
    ex = EXPERIMENTS[key]
    sc = load_scenario(scenario_dir / ex.scenario)
    cfg = load_config(sc.config_path) if cfg is None else cfg
    world = World(sc, cfg)
    dur = sc.duration_s if duration_s is None else min(duration_s, sc.duration_s)
    if supervised:
        from psn_daemon.experiments.supervisor import as_run_result, supervised_run

        prior = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, x0=ex.x0))
        srun = supervised_run(world, prior, use_x0=True, duration_s=dur, seed=seed)
        run = as_run_result(srun, "supervised", world.sensor_names)
    else:
        run = run_offline(world, cfg, x0=np.array(ex.x0), duration_s=dur, seed=seed, tuning=tuning)
    return ExperimentResult(key=key, title=ex.title, run=run, metrics=ex.score(run, dur))
