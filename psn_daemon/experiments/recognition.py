"""Recognition in simulation: which object, how large, where, beside the Cramér-Rao bound.

Each run samples one of the object scenarios (``config/scenarios/object_*.yaml``: cylinders of
r = 15, 25, 32.75, 50 and 70 mm, a plate facing the palm and a turning one, and three objects
outside every model: a box edge, a specular sphere and two cylinders side by side) at the
filter rate (:meth:`~psn_daemon.sim.world.World.sample`, the mismatched truth) and steps a
:class:`~psn_daemon.estimation.bank.RecognitionBank` over the default candidates (a cylinder of
unknown radius and a flat surface) through it, frame by frame, with no ``filter.x0``. It runs
on the scenarios' own layout (psn4, four sensors), on :data:`FAN8` (eight sensors over 80 mm
of the palm, tilted inwards by up to 20°) and on ``config/psn8.yaml`` (psn4's palm row and two
sensors on each finger) where it is shipped: four sensors cannot tell the objects apart.

The figures and their bounds (per run; units mm, deg, s):

- *class*: from 0.5 s after the bank's first TRACKING on, the share of steps whose class is
  the true one (CYLINDER, PLANE; the objects outside every model: UNKNOWN): at least 95 %.
- *position*: RMSE of the published position (the cylinder's centre, the surface's nearest
  point to G) over the steps recognised as the true class with the object's surface within
  :data:`RANGE_MM` of the palm: at most 1 mm.
- *radius*: the largest radius error over the last 0.5 s recognised as a cylinder: within
  2 mm, or 2 sigma of the CRLB where that is wider.
- *orientation* (plates): the largest error of the bearing of the nearest point, likewise
  against 2° or 2 sigma of the CRLB.
- *unknown*: for an object outside every model, the time from its first being seen to the
  last step it is reported as a recognised class (0 when it never is): at most 0.3 s.

The CRLB is the Fisher information of one frame, ``H^T R^-1 H`` over the model's static
states (``q1, q2, lambda`` and the radius) at the true state and the model's h, inverted: the
sigma one frame of noise-only data allows (the filter's process noise keeps it from averaging
many frames of a moving object). Its position and size sigmas stand beside each figure.

The paper's experiments 4.1-4.3 are also run through the bank (:func:`paper_rows`), scored by
the paper's own bounds (:mod:`psn_daemon.experiments.paper`).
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
from psn_daemon.estimation.bank import DEFAULT_CANDIDATES, RecognitionBank, recognise
from psn_daemon.experiments.supervisor import Check, SupervisedRun
from psn_daemon.messages import ObjectClass, TrackState
from psn_daemon.model.layouts import fan_config
from psn_daemon.model.measurement import SensorArray
from psn_daemon.model.objects import CylinderRadius, Plane
from psn_daemon.sim.scenario import load_scenario
from psn_daemon.sim.world import World

FloatArray = NDArray[np.float64]
SCENARIO_DIR = Path(__file__).resolve().parents[2] / "config" / "scenarios"

#: the object scenarios, in table order
SCENARIOS: tuple[str, ...] = (
    "object_cylinder_r15", "object_cylinder_r25", "object_cylinder_r32_75",
    "object_cylinder_r50", "object_cylinder_r70", "object_plane", "object_plane_tilted",
    "object_edge", "object_unknown_sphere", "object_unknown_two_cylinders")
#: the eight-sensor layout: (m, width mm, tilt deg) of :func:`~psn_daemon.model.layouts.fan_config`
FAN8 = (8, 80.0, 20.0)
#: the shipped eight-sensor layout (psn4's palm row and two sensors on each finger)
PSN8 = SCENARIO_DIR.parent / "psn8.yaml"
#: the range within which the position is scored, mm
RANGE_MM = 100.0
CLASS_MIN = 0.95
CLASS_FROM_S = 0.5
POSITION_RMSE_MM = 1.0
RADIUS_MM = 2.0
BEARING_DEG = 2.0
UNKNOWN_S = 0.3
#: the shape kinds of the simulated world and the class each should be recognised as
TRUE_CLASS: dict[str, ObjectClass] = {"cylinder": ObjectClass.CYLINDER,
                                      "plane": ObjectClass.PLANE}
TRACKING = int(TrackState.TRACKING)


def bank_config(cfg: PsnConfig, candidates: tuple[str, ...] = DEFAULT_CANDIDATES) -> PsnConfig:
    """``cfg`` with recognition among ``candidates`` (the radius state starting mid-range)."""
    lo, hi = cfg.object.radius_range
    return dataclasses.replace(cfg, object=dataclasses.replace(
        cfg.object, model=candidates[0], radius=0.5 * (lo + hi), candidates=candidates))


def layouts(scenario_cfg: PsnConfig) -> dict[str, PsnConfig]:
    """The layouts the experiment runs on: the scenarios' own, :data:`FAN8`, and the shipped
    eight-sensor layout ``config/psn8.yaml`` where it exists."""
    m, width, tilt = FAN8
    out = {"psn4": scenario_cfg, "fan8": fan_config(m, width_mm=width, tilt_deg=tilt)}
    if PSN8.is_file():
        out["psn8"] = load_config(PSN8)
    return out


@dataclass(frozen=True, eq=False)
class RecognitionRun:
    """One run through the bank, one row per frame.

    :param name: the scenario; ``layout`` the layout's name.
    :param kind: the true shape's kind (``cylinder``, ``plane``, ``edge``, ...).
    :param true_class: the class it should be recognised as (UNKNOWN outside every model).
    :param true_size: its radius (mm), or for a plate NaN (the bearing is per frame:
        ``atan2(truth q1, truth q2)``).
    :param t: board time, s (n,); ``truth`` (n, 5) the true state (the reference point).
    :param state: the bank's track state per frame; ``cls`` the class, ``prob`` its
        probability, ``size`` and ``size_sigma`` (mm or rad), ``x`` (n, 5) the published state.
    """

    name: str
    layout: str
    kind: str
    true_class: ObjectClass
    true_size: float
    t: FloatArray
    truth: FloatArray
    state: NDArray[np.int8]
    cls: NDArray[np.int8]
    prob: FloatArray
    size: FloatArray
    size_sigma: FloatArray
    x: FloatArray
    crb: tuple[float, float]


def recognised_run(world: World, cfg: PsnConfig, layout: str, seed: int | None = None,
                   duration_s: float | None = None) -> RecognitionRun:
    """Sample ``world`` at ``cfg``'s rate and step a fresh bank (``cfg``'s candidates; no
    ``filter.x0``) through it."""
    rate = cfg.filter.rate_hz
    dur = world.duration_s if duration_s is None else min(duration_s, world.duration_s)
    n = round(dur * rate) + 1
    t = np.arange(n) / rate
    rng = np.random.default_rng(world.scenario.seed if seed is None else seed)
    y = world.sample(t[:, None], rng)
    bank = RecognitionBank(cfg, use_x0=False)
    state = np.empty(n, dtype=np.int8)
    cls = np.empty(n, dtype=np.int8)
    prob, size, sig = np.empty(n), np.empty(n), np.empty(n)
    x = np.empty((n, 5))
    tl = t.tolist()
    for k in range(n):
        state[k] = bank.step(tl[k], y[k])
        xk, _, rec = recognise(bank)
        x[k] = xk
        cls[k], prob[k], size[k], sig[k] = int(rec.cls), rec.probability, rec.size, \
            rec.size_sigma
    shape = world.shape
    kind = shape.kind
    true_size = float(getattr(shape, "radius", math.nan)) if kind == "cylinder" else math.nan
    truth = world.object_state(t).as_vector()
    return RecognitionRun(name=world.scenario.name, layout=layout, kind=kind,
                          true_class=TRUE_CLASS.get(kind, ObjectClass.UNKNOWN),
                          true_size=true_size, t=t, truth=truth, state=state, cls=cls,
                          prob=prob, size=size, size_sigma=sig, x=x,
                          crb=crb_sigmas(cfg, kind, truth[-1], true_size))


def crb_sigmas(cfg: PsnConfig, kind: str, truth: FloatArray, radius: float
               ) -> tuple[float, float]:
    """One frame's Cramér-Rao sigmas at a true state (module docstring): the position's
    ``sqrt(C_q1 + C_q2)`` (mm) and the size's (radius mm, or a plate's bearing in deg); NaN
    for an object outside every model, or where the frame does not determine the states."""
    arr = SensorArray.from_config(cfg)
    if kind == "cylinder":
        x = np.array([truth[0], 0.0, truth[2], 0.0, truth[4], radius])
        meas = CylinderRadius().measure(x, arr)
        cols = [0, 2, 4, 5]
    elif kind == "plane":
        meas = Plane().measure(np.array([truth[0], 0.0, truth[2], 0.0, truth[4]]), arr)
        cols = [0, 2, 4]
    else:
        return (math.nan, math.nan)
    H = meas.H[meas.valid][:, cols]
    w = 1.0 / cfg.r_diag()[meas.valid]
    if H.shape[0] < len(cols):
        return (math.inf, math.inf)
    try:
        C = np.linalg.inv(H.T @ (H * w[:, None]))
    except np.linalg.LinAlgError:
        return (math.inf, math.inf)
    pos = math.sqrt(max(C[0, 0] + C[1, 1], 0.0))
    if kind == "cylinder":
        return (pos, math.sqrt(max(C[3, 3], 0.0)))
    q1, q2 = float(truth[0]), float(truth[2])
    rho2 = q1 * q1 + q2 * q2
    j = np.array([q2 / rho2, -q1 / rho2])
    return (pos, math.degrees(math.sqrt(max(float(j @ C[:2, :2] @ j), 0.0))))


# -- figures (plain arrays) -------------------------------------------------------------------


def first_index(mask: NDArray[np.bool_]) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else -1


def class_share(run: RecognitionRun) -> float:
    """The share of steps with the true class from CLASS_FROM_S after the first TRACKING
    (for an object outside every model, from the first step it is seen); 0 when never."""
    if run.true_class is ObjectClass.UNKNOWN:
        k0 = first_index(run.state != int(TrackState.NO_OBJECT))
    else:
        k0 = first_index(run.state == TRACKING)
    if k0 < 0:
        return 0.0
    after = run.t >= run.t[k0] + CLASS_FROM_S
    return float(np.mean(run.cls[after] == int(run.true_class))) if after.any() else 0.0


def scored(run: RecognitionRun) -> NDArray[np.bool_]:
    """Steps recognised as the true class with the object within RANGE_MM of the palm (its
    surface: a cylinder's centre less its radius, a surface's nearest point)."""
    r = run.true_size if run.true_class is ObjectClass.CYLINDER else 0.0
    near = np.hypot(run.truth[:, 0], run.truth[:, 2]) - r <= RANGE_MM
    return near & (run.cls == int(run.true_class)) & (run.true_class is not ObjectClass.UNKNOWN)


def position_rmse(run: RecognitionRun) -> float:
    """RMSE of the published position over :func:`scored` steps, mm (NaN with none)."""
    m = scored(run)
    if not m.any():
        return math.nan
    e = np.hypot(run.x[m, 0] - run.truth[m, 0], run.x[m, 2] - run.truth[m, 2])
    return float(np.sqrt(np.mean(e * e)))


def size_error(run: RecognitionRun) -> float:
    """The largest size error over the last 0.5 s of :func:`scored` steps: radius (mm) or
    bearing (deg); NaN with none."""
    m = scored(run) & (run.t >= run.t[-1] - 0.5)
    if not m.any():
        return math.nan
    if run.true_class is ObjectClass.CYLINDER:
        return float(np.max(np.abs(run.size[m] - run.true_size)))
    b = np.arctan2(run.truth[m, 0], run.truth[m, 2])
    return float(np.degrees(np.max(np.abs(run.size[m] - b))))


def unknown_latency(run: RecognitionRun) -> float:
    """Time from the object's first being seen to the last step with a recognised class, s
    (0 when it never has one; inf when it is never seen)."""
    seen = first_index(run.state != int(TrackState.NO_OBJECT))
    if seen < 0:
        return math.inf
    rec = np.flatnonzero(run.cls != int(ObjectClass.UNKNOWN))
    if not rec.size:
        return 0.0
    return float(run.t[min(rec[-1] + 1, len(run.t) - 1)] - run.t[seen])


def checks_of(run: RecognitionRun) -> list[Check]:
    """The run's figures against their bounds (module docstring)."""
    label = f"{run.layout}: {run.name}"
    out = [Check("class correct from 0.5 s after tracking starts", label,
                 100.0 * (1.0 - class_share(run)), 100.0 * (1.0 - CLASS_MIN), "% wrong")]
    if run.true_class is ObjectClass.UNKNOWN:
        out.append(Check("UNKNOWN: last recognised step after first seen", label,
                         unknown_latency(run), UNKNOWN_S, "s"))
        return out
    rmse = position_rmse(run)
    out.append(Check(f"position RMSE once recognised, within {RANGE_MM:g} mm", label,
                     math.inf if rmse != rmse else rmse, POSITION_RMSE_MM, "mm"))
    err = size_error(run)
    crb_size = run.crb[1]
    if run.true_class is ObjectClass.CYLINDER:
        out.append(Check("radius error, last 0.5 s", label, math.inf if err != err else err,
                         max(RADIUS_MM, 2.0 * crb_size), "mm"))
    else:
        out.append(Check("orientation error, last 0.5 s", label, math.inf if err != err else err,
                         max(BEARING_DEG, 2.0 * crb_size), "deg"))
    return out


def confusion(runs: Iterable[RecognitionRun]) -> dict[tuple[str, str], list[int]]:
    """Per (layout, true class): the steps reported as each class (ObjectClass order), from
    CLASS_FROM_S after the first TRACKING (first seen for the unknown objects)."""
    out: dict[tuple[str, str], list[int]] = {}
    for r in runs:
        unk = r.true_class is ObjectClass.UNKNOWN
        k0 = first_index(r.state != int(TrackState.NO_OBJECT) if unk else r.state == TRACKING)
        row = out.setdefault((r.layout, r.true_class.name), [0] * len(ObjectClass))
        if k0 < 0:
            continue
        after = r.t >= r.t[k0] + CLASS_FROM_S
        for c in ObjectClass:
            row[int(c)] += int(np.count_nonzero(r.cls[after] == int(c)))
    return out


@dataclass(frozen=True, eq=False)
class RecognitionReport:
    """Every run, its checks, and the paper's experiments through the bank."""

    runs: tuple[RecognitionRun, ...]
    checks: tuple[Check, ...]
    paper: tuple[tuple[str, str, str, float, float, str, bool], ...] = ()

    def passed(self, layout: str) -> bool:
        return all(c.passed for c in self.checks if c.scenario.startswith(f"{layout}:"))

    @property
    def paper_passed(self) -> bool:
        return all(p[6] for p in self.paper)


def paper_rows(cfg: PsnConfig | None = None, keys: tuple[str, ...] | None = None
               ) -> list[tuple[str, str, str, float, float, str, bool]]:
    """The paper's experiments 4.1-4.3 through the bank (default candidates; the
    experiment's initial state as ``filter.x0``, a prior the acquisition tries), scored by
    their own metrics: ``(key, metric, paper, value, bound, unit, passed)``; ``keys`` picks
    the experiments (default: all)."""
    from psn_daemon.experiments.paper import EXPERIMENTS
    from psn_daemon.experiments.paper import SCENARIO_DIR as PAPER_DIR
    from psn_daemon.experiments.supervisor import as_run_result

    rows = []
    for key, ex in EXPERIMENTS.items():
        if keys is not None and key not in keys:
            continue
        sc = load_scenario(PAPER_DIR / ex.scenario)
        base = load_config(sc.config_path) if cfg is None else cfg
        world = World(sc, base)
        bcfg = bank_config(dataclasses.replace(
            base, filter=dataclasses.replace(base.filter, x0=ex.x0)))
        run = _supervised_like(world, bcfg)
        res = ex.score(as_run_result(run, "recognition", world.sensor_names), sc.duration_s)
        for m in res:
            rows.append((key, m.name, m.paper, m.value, m.bound, m.unit, m.passed))
    return rows


def _supervised_like(world: World, cfg: PsnConfig) -> SupervisedRun:
    """:func:`~psn_daemon.experiments.supervisor.supervised_run` with the bank in place of
    the supervisor (the paper's scorers take its arrays)."""
    rate = cfg.filter.rate_hz
    n = round(world.duration_s * rate) + 1
    t = np.arange(n) / rate
    y = world.sample(t[:, None], np.random.default_rng(world.scenario.seed))
    bank = RecognitionBank(cfg, use_x0=True)
    state = np.empty(n, dtype=np.int8)
    x, var = np.empty((n, 5)), np.empty((n, 5))
    nis, used = np.full(n, np.nan), np.zeros(n, dtype=int)
    tl = t.tolist()
    for k in range(n):
        state[k] = bank.step(tl[k], y[k])
        xk, Pk = bank.published()
        x[k], var[k] = xk, np.diag(Pk)
        tr = bank.track
        if tr is not None and tr.out.n_used:
            nis[k], used[k] = tr.out.nis, tr.out.n_used
    thr = bank.scfg.presence_sigma * np.sqrt(cfg.r_diag())
    return SupervisedRun(name=world.scenario.name, t=t, truth=world.object_state(t).as_vector(),
                         signal=world.response(t[:, None]), y=y, state=state, x=x, var=var,
                         threshold=thr, events=tuple(bank.events), stuck=tuple(bank.stuck),
                         nis=nis, n_used=used)


def run_checks(cfg: PsnConfig | None = None, *, scenarios: tuple[str, ...] = SCENARIOS,
               layout_names: tuple[str, ...] = ("psn4", "fan8", "psn8"), paper: bool = True,
               scenario_dir: Path = SCENARIO_DIR,
               progress: Callable[[str], None] | None = None) -> RecognitionReport:
    """Every object scenario on every layout through the bank, scored (module docstring);
    ``cfg`` replaces the scenarios' own config as the first layout."""
    say = progress or (lambda s: None)
    runs: list[RecognitionRun] = []
    for name in scenarios:
        sc = load_scenario(scenario_dir / f"{name}.yaml")
        base = cfg if cfg is not None else load_config(sc.config_path)
        for lay, lcfg in layouts(base).items():
            if lay not in layout_names:
                continue
            say(f"{lay}: {name}")
            world = World(sc, lcfg)
            runs.append(recognised_run(world, bank_config(lcfg), lay))
    checks = tuple(c for r in runs for c in checks_of(r))
    return RecognitionReport(runs=tuple(runs), checks=checks,
                             paper=tuple(paper_rows(cfg)) if paper else ())
