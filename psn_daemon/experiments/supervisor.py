"""The supervisor's checks in simulation: presence, acquisition from nothing, loss, re-acquisition.

Each check runs shipped scenarios (``config/scenarios/supervisor_*.yaml``) offline: the world is
sampled at the filter rate (:meth:`~psn_daemon.sim.world.World.sample`, with the scenario's
stuck sensors, ambient steps and occlusions) and fed to
:class:`~psn_daemon.estimation.supervisor.Supervisor` one frame at a time, as the daemon does.
The state, the published estimate and its covariance (``Supervisor.published()``) are kept per
step and scored by the metric functions below, which take plain arrays so they can be checked
on synthetic state sequences. Units: s, mm, mV; frame G.

The world's sensors are the scenarios' simulated heads (their ``truth.betas``, eq. (1) times
Fig. 2-like errors); the supervisor and its filters run the config's betas, which for
``config/psn4.yaml`` are the calibration of those heads (``psn-daemon calibrate`` on the
calibration sweep). At the field's edge the heads' own betas would bias the estimate by about
2 mm against that truth (mostly its angle law, ``cos(theta)**1.1`` with a knee at 72 degrees,
against eq. (1)'s ``cos(beta3 theta)``), the calibration by less than 1 mm.

The checks and their bounds:

- *leave*: time from the object's signals reaching the noise floor (every sensor's noiseless
  true signal below its presence threshold, ``presence_sigma * sqrt(R)``) to LOST or
  NO_OBJECT, with no TRACKING after it: at most 50 ms.
- *enter*: with no ``filter.x0`` (``use_x0=False``), time from the object being both seen
  (the first state other than NO_OBJECT) and in the field (q2 <= 120 mm) to TRACKING with a
  position error below 1 mm: at most 0.3 s, on a grid of lateral offsets, reflectances and
  stopping ranges (:data:`ENTER_GRID`) and the shipped entering scenarios. A failing case's
  row also gives the best error any unbiased estimator could reach by the bound
  (:func:`enter_crlb`): where it is above 1 mm, the frames seen do not hold the information.
- *re-acquire*: after an occlusion (the scenario's ``faults.occlusions``), time from the
  signals returning to TRACKING with a position error below 1 mm: at most 0.2 s.
- *no object*: TRACKING samples with no object in front of the sensors (noise, ambient steps,
  stuck sensors): none.
- *stuck sensor*: a sensor sticking while tracked: TRACKING on at least 99 % of the steps
  from a second after the fault on (the supervisor must drop it, not the track).
- *3 sigma*: while TRACKING, the share of steps whose error lies outside 3 sigma of the
  published P, per axis, over every run with an object: at most 1 %.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.loader import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.supervisor import Supervisor, SupervisorConfig, Transition
from psn_daemon.experiments.runner import RunResult
from psn_daemon.messages import TrackState
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.sim.scenario import Scenario, load_scenario
from psn_daemon.sim.trajectories import ConstantReflectance, Piecewise
from psn_daemon.sim.world import World

FloatArray = NDArray[np.float64]
StateArray = NDArray[np.int8]
SCENARIO_DIR = Path(__file__).resolve().parents[2] / "config" / "scenarios"

TRACKING = int(TrackState.TRACKING)
GONE = (int(TrackState.LOST), int(TrackState.NO_OBJECT))

#: the field an object must be acquired in: |q1| <= 20 mm, q2 <= FIELD_Q2_MM
FIELD_Q2_MM = 120.0
#: position error of a lock, mm
LOCK_ERR_MM = 1.0
#: the enter grid: lateral offsets (mm), reflectances, stopping ranges (mm)
ENTER_GRID: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]] = (
    (-20.0, -10.0, 0.0, 10.0, 20.0), (0.2, 0.5, 1.0), (60.0, 90.0, 120.0))

LEAVE_BOUND_S = 0.05
ENTER_BOUND_S = 0.3
REACQUIRE_BOUND_S = 0.2
COVERAGE_BOUND = 0.01
STUCK_TRACKING_MIN = 0.99


# -- runs -----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SupervisedRun:
    """One offline run through the supervisor, one row per frame.

    :param t: board time, s (n,).
    :param truth: true state ``[q1, q1_dot, q2, q2_dot, lambda]``, (n, 5).
    :param signal: noiseless true signals, mV, (n, m) (for the noise floor).
    :param y: the samples fed to the supervisor, mV, (n, m).
    :param state: the track state after each frame (:class:`TrackState` values), (n,).
    :param x: the published state (NaN in NO_OBJECT), (n, 5); empty when not kept.
    :param var: the published covariance's diagonal, (n, 5); empty when not kept.
    :param threshold: each sensor's presence threshold, ``presence_sigma * sqrt(R)``, mV (m,).
    :param events: the supervisor's transitions.
    :param stuck: the sensors the supervisor holds as stuck at the end.
    :param nis: the published filter's NIS per frame (NaN without one or without an update).
    :param n_used: sensors in the published filter's update per frame (0 without one).
    """

    name: str
    t: FloatArray
    truth: FloatArray
    signal: FloatArray
    y: FloatArray
    state: StateArray
    x: FloatArray
    var: FloatArray
    threshold: FloatArray
    events: tuple[Transition, ...]
    stuck: tuple[bool, ...]
    nis: FloatArray
    n_used: NDArray[np.int_]

    @property
    def position_error(self) -> FloatArray:
        """Distance between the published and the true centre, mm (NaN in NO_OBJECT)."""
        return np.hypot(self.x[:, 0] - self.truth[:, 0], self.x[:, 2] - self.truth[:, 2])


def supervised_run(world: World, cfg: PsnConfig, *, use_x0: bool,
                   scfg: SupervisorConfig | None = None, duration_s: float | None = None,
                   seed: int | None = None, keep: bool = True) -> SupervisedRun:
    """Sample ``world`` at the config's rate for ``duration_s`` (default the scenario's) and step
    a fresh :class:`Supervisor` through it. ``keep`` False stores no published state (long runs
    whose states are all that is scored)."""
    rate = cfg.filter.rate_hz
    dur = world.duration_s if duration_s is None else min(duration_s, world.duration_s)
    n = round(dur * rate) + 1
    t = np.arange(n) / rate
    rng = np.random.default_rng(world.scenario.seed if seed is None else seed)
    y = world.sample(t[:, None], rng)
    sup = Supervisor(cfg, scfg, use_x0=use_x0)
    state = np.empty(n, dtype=np.int8)
    x = np.empty((n if keep else 0, 5))
    var = np.empty((n if keep else 0, 5))
    nis = np.full(n if keep else 0, np.nan)
    used = np.zeros(n if keep else 0, dtype=int)
    tl = t.tolist()
    step = sup.step
    for k in range(n):
        state[k] = step(tl[k], y[k])
        if keep:
            xk, Pk = sup.published()
            x[k] = xk
            var[k] = np.diag(Pk)
            tr = sup.track
            if tr is not None and tr.out.n_used:
                nis[k] = tr.out.nis
                used[k] = tr.out.n_used
    signal = world.response(t[:, None]) if keep else np.empty((0, world.m))
    truth = world.object_state(t).as_vector() if keep else np.empty((0, 5))
    thr = sup.scfg.presence_sigma * np.sqrt(cfg.r_diag())
    return SupervisedRun(name=world.scenario.name, t=t, truth=truth, signal=signal, y=y,
                         state=state, x=x, var=var, threshold=thr, events=tuple(sup.events),
                         stuck=tuple(sup.stuck), nis=nis, n_used=used)


def as_run_result(run: SupervisedRun, tuning: str, sensor_names: tuple[str, ...]) -> RunResult:
    """A supervised run as the paper's scorers take it: the published state and its sigmas
    (NaN where nothing is published) in place of the bare filter's."""
    return RunResult(scenario=run.name, tuning=tuning, t=run.t, truth=run.truth, estimate=run.x,
                     sigma=np.sqrt(run.var), y=run.y, nis=run.nis, n_used=run.n_used,
                     sensor_names=sensor_names)


# -- metrics (plain arrays) -----------------------------------------------------------------------


def first_index(mask: NDArray[np.bool_], start: int = 0) -> int:
    """The first index >= ``start`` where ``mask`` holds, or -1."""
    idx = np.flatnonzero(mask[start:])
    return start + int(idx[0]) if idx.size else -1


def noise_floor_index(signal: FloatArray, threshold: FloatArray, start: int = 0) -> int:
    """The first frame >= ``start`` at which every sensor's true signal (mV, (n, m)) is below
    its presence ``threshold`` (mV, (m,)), or -1."""
    return first_index(np.all(signal < threshold, axis=1), start)


def leave_latency(t: FloatArray, state: StateArray, signal: FloatArray, threshold: FloatArray,
                  t_from: float = 0.0) -> float:
    """Time (s) from the signals reaching the noise floor after ``t_from`` to LOST or
    NO_OBJECT with no TRACKING after it (0 when the track was already dropped; inf when it
    never is, or the signals never reach the floor)."""
    floor = noise_floor_index(signal, threshold, first_index(t >= t_from))
    if floor < 0:
        return math.inf
    k0 = floor
    trk = np.flatnonzero(state[floor:] == TRACKING)
    if trk.size:
        k0 = floor + int(trk[-1]) + 1
        if k0 >= len(t):
            return math.inf
    gone = first_index(np.isin(state, GONE), k0)
    return math.inf if gone < 0 else float(t[gone] - t[floor])


def acquisition_latency(t: FloatArray, state: StateArray, err: FloatArray, q2: FloatArray,
                        field_q2_mm: float = FIELD_Q2_MM, err_mm: float = LOCK_ERR_MM) -> float:
    """Time (s) from the object being both seen (a state other than NO_OBJECT) and in the
    field (true ``q2`` <= ``field_q2_mm``) to TRACKING with position error ``err`` below
    ``err_mm`` (0 when it already is; inf when it never is or never both seen and in the
    field)."""
    seen = first_index(state != int(TrackState.NO_OBJECT))
    inside = first_index(q2 <= field_q2_mm)
    if seen < 0 or inside < 0:
        return math.inf
    start = max(seen, inside)
    lock = first_index((state == TRACKING) & (err < err_mm), start)
    return math.inf if lock < 0 else float(t[lock] - t[start])


def position_crlb(cfg: PsnConfig, truth: FloatArray) -> float:
    """The Cramér-Rao bound on the position, ``sqrt(C_q1 + C_q2)`` (mm), of one unknown
    (q1, q2, lambda) seen in every frame of ``truth`` ((n, 5) true states, one a frame) through
    eq. (1) with the config's sensors and R: the inverse of the frames' summed Fisher
    information ``H^T R^-1 H`` (inf where it is singular). For an object standing still, the
    smallest error an unbiased estimator could have after those frames."""
    arr = SensorArray.from_config(cfg)
    inv_r = 1.0 / cfg.r_diag()
    J = np.zeros((3, 3))
    for x in truth:
        m = measure(x, arr)
        H = m.H[m.valid][:, (0, 2, 4)]
        J += H.T @ (H * inv_r[m.valid][:, None])
    try:
        C = np.linalg.inv(J)
    except np.linalg.LinAlgError:
        return math.inf
    v = float(C[0, 0] + C[1, 1])
    return math.sqrt(v) if math.isfinite(v) and v >= 0.0 else math.inf


def enter_crlb(run: SupervisedRun, cfg: PsnConfig, bound_s: float = ENTER_BOUND_S) -> float:
    """The best position error (mm) at ``bound_s`` after the enter check's start (the object
    both seen and in the field, :func:`acquisition_latency`): :func:`position_crlb` over the
    frames from that start to the deadline (NaN when the object is never both seen and in
    the field). The entering cases that fail stop as they enter the field, so those frames
    see one still object."""
    seen = first_index(run.state != int(TrackState.NO_OBJECT))
    inside = first_index(run.truth[:, 2] <= FIELD_Q2_MM)
    if seen < 0 or inside < 0:
        return math.nan
    start = max(seen, inside)
    frames = (run.t >= run.t[start]) & (run.t <= run.t[start] + bound_s + 1e-9)
    return position_crlb(cfg, run.truth[frames])


def reacquisition_latency(t: FloatArray, state: StateArray, err: FloatArray, t_back: float,
                          err_mm: float = LOCK_ERR_MM) -> float:
    """Time (s) from ``t_back`` (the signals return) to TRACKING with error below ``err_mm``."""
    back = first_index(t >= t_back)
    if back < 0:
        return math.inf
    lock = first_index((state == TRACKING) & (err < err_mm), back)
    return math.inf if lock < 0 else float(t[lock] - t[back])


def outside_3sigma(state: StateArray, x: FloatArray, var: FloatArray, truth: FloatArray
                   ) -> tuple[int, int, int]:
    """Over the TRACKING frames: how many have the q1 error, and the q2 error, outside 3 sigma
    of the published variance; and how many frames there were. ``(n_q1, n_q2, n)``."""
    trk = state == TRACKING
    e = np.abs(x[trk] - truth[trk])
    s3 = 3.0 * np.sqrt(var[trk])
    return int(np.sum(~(e[:, 0] <= s3[:, 0]))), int(np.sum(~(e[:, 2] <= s3[:, 2]))), int(trk.sum())


def tracking_entries(state: StateArray) -> int:
    """How many times the state enters TRACKING (from any other state or at the first frame)."""
    trk = state == TRACKING
    return int(trk[0]) + int(np.sum(trk[1:] & ~trk[:-1])) if trk.size else 0


# -- checks ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Check:
    """One measured figure of one run against its bound (pass when ``value <= bound``)."""

    check: str
    scenario: str
    value: float
    bound: float
    unit: str

    @property
    def passed(self) -> bool:
        return bool(self.value <= self.bound)


def _scenario(name: str, scenario_dir: Path) -> Scenario:
    return load_scenario(scenario_dir / f"{name}.yaml")


def enter_world(base: Scenario, cfg: PsnConfig, q1: float, lam: float, q2_stop: float) -> World:
    """The entering path of ``base`` (``supervisor_enter``) at another lateral offset,
    reflectance and stopping range: 0.5 s out of range at q2 = 320 mm, 1 s in, then still."""
    traj = Piecewise.from_waypoints([0.0, 0.5, 1.5, base.duration_s], [q1] * 4,
                                    [320.0, 320.0, q2_stop, q2_stop], "smooth")
    sc = dataclasses.replace(base, name=f"enter q1={q1:g} lambda={lam:g} q2={q2_stop:g}",
                             trajectory=traj, reflectance=ConstantReflectance(lam))
    return World(sc, cfg)


def _err(run: SupervisedRun) -> FloatArray:
    return run.position_error


def check_leave(run: SupervisedRun, t_from: float) -> Check:
    return Check("leave: LOST/NO_OBJECT after the noise floor", run.name,
                 leave_latency(run.t, run.state, run.signal, run.threshold, t_from),
                 LEAVE_BOUND_S, "s")


def check_enter(run: SupervisedRun, cfg: PsnConfig | None = None) -> Check:
    """The enter check; with ``cfg``, a failing case's scenario also names its best error by
    the bound (:func:`enter_crlb`, the bound itself unchanged)."""
    c = Check("enter (no x0): TRACKING, error < 1 mm, after seen in field", run.name,
              acquisition_latency(run.t, run.state, _err(run), run.truth[:, 2]),
              ENTER_BOUND_S, "s")
    if cfg is None or c.passed:
        return c
    best = enter_crlb(run, cfg)
    return dataclasses.replace(c, scenario=f"{run.name} (CRLB-limited best error at "
                                           f"{ENTER_BOUND_S:g} s: {best:.2f} mm)")


def check_reacquire(run: SupervisedRun, t_back: float) -> Check:
    return Check("re-acquire: TRACKING, error < 1 mm, after the occlusion", run.name,
                 reacquisition_latency(run.t, run.state, _err(run), t_back), REACQUIRE_BOUND_S, "s")


def check_no_object(run: SupervisedRun) -> Check:
    dur = run.t[-1] - run.t[0]
    locks = tracking_entries(run.state)
    return Check(f"no object ({dur / 60:.3g} min): TRACKING samples",
                 f"{run.name} ({locks} lock{'s' if locks != 1 else ''})",
                 float(np.sum(run.state == TRACKING)), 0.0, "")


def check_stuck(run: SupervisedRun, t_fault: float) -> Check:
    after = run.t >= t_fault + 1.0
    share = float(np.mean(run.state[after] == TRACKING)) if after.any() else 0.0
    return Check("stuck sensor: steps not TRACKING from 1 s after the fault", run.name,
                 (1.0 - share) * 100.0, (1.0 - STUCK_TRACKING_MIN) * 100.0, "%")


def check_coverage(runs: Iterable[SupervisedRun]) -> tuple[Check, Check]:
    n1 = n2 = n = 0
    for r in runs:
        a, b, c = outside_3sigma(r.state, r.x, r.var, r.truth)
        n1, n2, n = n1 + a, n2 + b, n + c
    share1 = 100.0 * n1 / n if n else math.inf
    share2 = 100.0 * n2 / n if n else math.inf
    label = f"every run with an object ({n} TRACKING steps)"
    return (Check("3 sigma: q1 error outside 3 sigma of P while TRACKING", label, share1,
                  100 * COVERAGE_BOUND, "%"),
            Check("3 sigma: q2 error outside 3 sigma of P while TRACKING", label, share2,
                  100 * COVERAGE_BOUND, "%"))


@dataclass(frozen=True, eq=False)
class SupervisorReport:
    """Every check, and the enter grid's per-case latencies (the worst is a check too)."""

    checks: tuple[Check, ...]
    enter_cases: tuple[Check, ...]
    #: per run with an object: (name, q1 outside 3 sigma, q2 outside, TRACKING steps)
    coverage: tuple[tuple[str, int, int, int], ...] = ()

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)


def run_checks(cfg: PsnConfig | None = None, *, grid: bool = True,
               no_object_s: float | None = None, scenario_dir: Path = SCENARIO_DIR,
               progress: Callable[[str], None] | None = None) -> SupervisorReport:
    """Run every supervisor scenario and score it (see the module docstring).

    ``grid`` False skips the enter grid (the shipped entering scenarios still run);
    ``no_object_s`` shortens the runs without an object to that many seconds (default: the
    scenarios' own, ten minutes for ``supervisor_no_object_10min``).
    """
    say = progress or (lambda s: None)
    checks: list[Check] = []
    with_object: list[SupervisedRun] = []

    def world(name: str) -> World:
        sc = _scenario(name, scenario_dir)
        return World(sc, cfg if cfg is not None else load_config(sc.config_path))

    def psn(w: World) -> PsnConfig:
        return w.cfg

    for name, t_from in (("supervisor_leave", 2.0), ("supervisor_pass_by", 1.3)):
        say(name)
        w = world(name)
        r = supervised_run(w, psn(w), use_x0=True)
        with_object.append(r)
        checks.append(check_leave(r, t_from))
    enter_cases: list[Check] = []
    for name in ("supervisor_enter", "supervisor_edge_stop"):
        say(name)
        w = world(name)
        r = supervised_run(w, psn(w), use_x0=False)
        with_object.append(r)
        enter_cases.append(check_enter(r, psn(w)))
    if grid:
        base = _scenario("supervisor_enter", scenario_dir)
        base_cfg = cfg if cfg is not None else load_config(base.config_path)
        for q1 in ENTER_GRID[0]:
            for lam in ENTER_GRID[1]:
                for q2 in ENTER_GRID[2]:
                    w = enter_world(base, base_cfg, q1, lam, q2)
                    say(w.scenario.name)
                    r = supervised_run(w, base_cfg, use_x0=False)
                    with_object.append(r)
                    enter_cases.append(check_enter(r, base_cfg))
    worst = max(enter_cases, key=lambda c: c.value)
    checks.append(Check(f"enter (no x0), worst of {len(enter_cases)} cases", worst.scenario,
                        worst.value, ENTER_BOUND_S, "s"))
    say("supervisor_occlusion")
    w = world("supervisor_occlusion")
    r = supervised_run(w, psn(w), use_x0=True)
    with_object.append(r)
    occ = w.faults.occlusions[0].window.until_s
    checks.append(check_reacquire(r, occ if occ is not None else math.inf))
    say("supervisor_stuck")
    w = world("supervisor_stuck")
    r = supervised_run(w, psn(w), use_x0=True)
    with_object.append(r)
    checks.append(check_stuck(r, w.faults.stuck[0].at_s))
    for name in ("supervisor_no_object", "supervisor_ambient_steps", "supervisor_no_object_10min"):
        say(name)
        w = world(name)
        checks.append(check_no_object(supervised_run(w, psn(w), use_x0=True,
                                                     duration_s=no_object_s, keep=False)))
    checks.extend(check_coverage(with_object))
    cov = tuple((r.name, *outside_3sigma(r.state, r.x, r.var, r.truth)) for r in with_object)
    return SupervisorReport(checks=tuple(checks), enter_cases=tuple(enter_cases), coverage=cov)
