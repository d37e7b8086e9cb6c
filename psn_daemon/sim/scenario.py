"""Load a simulated-world scenario (``spec: psn-scenario/1``) into a frozen :class:`Scenario`.

A scenario is the truth the simulated board and the offline experiments use: the object's shape,
trajectory and reflectance against time, the true sensor response and the PSN config whose
layout the world has. The format is documented in docs/simulated-board.md § Scenarios and the paper's
experiments and shown by ``config/scenarios/*.yaml``. Like pyvisa-sim's device files it is
versioned by a ``spec:`` key:
a missing or malformed spec, another major version or a newer minor version is rejected. Every
error is a :class:`~psn_daemon.errors.ConfigError` naming the file, the key path and the
expectation (via :mod:`psn_daemon.config.validate`).

Other modules add top-level sections (the board's electronics, fault injection) through
:data:`SCENARIO_SECTIONS`, exactly as :data:`psn_daemon.config.loader.SECTION_PARSERS` does for
configs: ``SCENARIO_SECTIONS["board"] = "psn_daemon.sim.board_config:parse_board"``; the parser
gets the section's :class:`Node` (``{}`` when absent) and its result lands in
``Scenario.sections["board"]``.
"""

from __future__ import annotations

import importlib
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from psn_daemon.config.validate import Fields, Node, load_yaml
from psn_daemon.errors import ConfigError
from psn_daemon.sim.objects import (
    OBJECT_KINDS,
    Cylinder,
    Edge,
    Plane,
    Shape,
    SphereSpecular,
    TwoCylinders,
)
from psn_daemon.sim.trajectories import (
    ConstantReflectance,
    Interp1,
    KeyframeReflectance,
    Piecewise,
    Polar,
    Reflectance,
    SinusoidApproach,
    Stationary,
    StepReflectance,
    Trajectory,
)
from psn_daemon.sim.truth import TruthParams

SCENARIO_SPEC = "psn-scenario/1"
_SPEC_NAME, _SPEC_MAJOR, _SPEC_MINOR = "psn-scenario", 1, 0

#: Optional top-level sections parsed by other modules: name -> "module:function".
#: Each function takes the section's :class:`Node` and returns a frozen dataclass.
SCENARIO_SECTIONS: dict[str, str] = {
    "board": "psn_daemon.sim.board_config:parse_board",
    "faults": "psn_daemon.sim.faults:parse_faults",
    "sweep": "psn_daemon.sim.sweep:parse_sweep",
}

DEFAULT_CONFIG = "../psn4.yaml"
_CORE_KEYS = ("spec", "name", "description", "duration_s", "seed", "config", "trajectory",
              "reflectance", "truth", "object")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Times in s, positions in mm in the gripper frame G.

    :param config_path: the PSN config whose sensor layout and betas the world uses (resolved
        against the scenario file's folder).
    :param seed: seed of the world's noise (``numpy.random.default_rng(seed)``).
    :param object: the object's shape (:mod:`psn_daemon.sim.objects`), which the trajectory's
        point places; None: the config's cylinder.
    :param sections: extra top-level sections parsed through :data:`SCENARIO_SECTIONS`.
    """

    name: str
    description: str
    duration_s: float
    seed: int
    config_path: Path
    trajectory: Trajectory
    reflectance: Reflectance
    truth: TruthParams
    object: Shape | None = None
    sections: dict[str, Any] = field(default_factory=dict, compare=False)
    source: str = "<memory>"


def load_scenario(path: str | Path) -> Scenario:
    """Read, validate and return the scenario at ``path``."""
    p = Path(path)
    return parse_scenario(load_yaml(p), source=str(p), base_dir=p.parent)


def loads_scenario(text: str, source: str = "<string>", base_dir: Path | None = None) -> Scenario:
    """Validate a scenario given as YAML text (``config:`` resolves against ``base_dir``)."""
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"malformed YAML: {exc}", path=source) from exc
    return parse_scenario(raw, source=source, base_dir=base_dir or Path.cwd())


def check_spec(node: Node) -> None:
    """Accept ``psn-scenario/1`` (or ``1.x`` with x <= this version's minor), reject the rest."""
    spec = node.as_str()
    m = re.fullmatch(r"([a-z-]+)/(\d+)(?:\.(\d+))?", spec)
    if m is None or m.group(1) != _SPEC_NAME:
        raise node.error(f"expected {SCENARIO_SPEC!r}, got {spec!r} (not a psn scenario spec)")
    major, minor = int(m.group(2)), int(m.group(3) or 0)
    if major != _SPEC_MAJOR:
        raise node.error(f"unsupported scenario spec {spec!r}: this psn reads {SCENARIO_SPEC!r}")
    if minor > _SPEC_MINOR:
        raise node.error(f"scenario spec {spec!r} is newer than this psn ({SCENARIO_SPEC!r}); "
                         "upgrade psn")


#: the longest scenario, s: a day, so that a soak of several hours fits in one scenario
MAX_DURATION_S = 86_400.0


def parse_scenario(raw: Any, *, source: str, base_dir: Path) -> Scenario:
    root = Node(raw, source)
    f = root.mapping(required=("spec", "name", "duration_s", "trajectory"),
                     optional=(*_CORE_KEYS, *SCENARIO_SECTIONS))
    check_spec(f.get("spec"))
    name = f.get("name").as_str()
    description = str(f.get("description").value) if f.opt("description") is not None else ""
    duration = f.get("duration_s").as_float(lo=0.0, lo_open=True, unit="s")
    if duration > MAX_DURATION_S:
        raise f.get("duration_s").error(f"expected at most {MAX_DURATION_S:g} s, got {duration}")
    seed = f.get("seed").as_int(lo=0) if "seed" in f else 0
    cfg_rel = f.get("config").as_str() if "config" in f else DEFAULT_CONFIG
    cfg_path = Path(cfg_rel)
    if not cfg_path.is_absolute():
        cfg_path = base_dir / cfg_path
    traj = parse_trajectory(f.get("trajectory"), duration)
    refl = (parse_reflectance(f.get("reflectance")) if f.opt("reflectance") is not None
            else ConstantReflectance(1.0))
    truth = parse_truth(f.get("truth")) if f.opt("truth") is not None else TruthParams()
    obj = parse_object(f.get("object")) if f.opt("object") is not None else None
    sections: dict[str, Any] = {}
    for sec, target in SCENARIO_SECTIONS.items():
        mod_name, func_name = target.split(":")
        parser: Callable[[Node], Any] = getattr(importlib.import_module(mod_name), func_name)
        sections[sec] = parser(f.get(sec, {}))
    return Scenario(name=name, description=description, duration_s=duration, seed=seed,
                    config_path=cfg_path, trajectory=traj, reflectance=refl, truth=truth,
                    object=obj, sections=sections, source=source)


# -- trajectory -----------------------------------------------------------------------------------


def _point(node: Node) -> tuple[float, float]:
    q = node.as_floats(2, unit="mm")
    for v in q:
        if abs(v) > 1000.0:
            raise node.error(f"expected [q1, q2] within ±1000 mm, got {list(q)}")
    return q[0], q[1]


def parse_trajectory(node: Node, duration_s: float) -> Trajectory:
    kind = node.mapping(required=("kind",), optional=(
        "kind", "q1", "q2", "start", "end", "approach_s", "axis", "amplitude", "frequency_hz",
        "phase_deg", "interpolation", "waypoints")).get("kind").as_str(
        choices=("stationary", "sinusoid", "piecewise", "polar"))
    if kind == "stationary":
        f = node.mapping(required=("kind", "q1", "q2"))
        return Stationary(q1=_mm(f, "q1"), q2=_mm(f, "q2"))
    if kind == "sinusoid":
        f = node.mapping(required=("kind", "start", "amplitude", "frequency_hz"),
                         optional=("end", "approach_s", "axis", "phase_deg"))
        start = _point(f.get("start"))
        end = _point(f.get("end")) if "end" in f else start
        t_end = (f.get("approach_s").as_float(lo=0.0, lo_open=True, unit="s")
                 if "approach_s" in f else duration_s)
        axis = f.get("axis").as_str(choices=("q1", "q2")) if "axis" in f else "q1"
        amp = f.get("amplitude").as_float(lo=0.0, hi=200.0, unit="mm")
        freq = f.get("frequency_hz").as_float(lo=0.0, hi=100.0, unit="Hz")
        phase = f.get("phase_deg").as_float(lo=-360, hi=360, unit="degrees") if "phase_deg" in f else 0.0
        return SinusoidApproach(start=start, end=end, t_end=t_end, axis=axis,  # type: ignore[arg-type]
                                amplitude=amp, frequency_hz=freq, phase=math.radians(phase))
    if kind == "polar":
        return _parse_polar(node)
    f = node.mapping(required=("kind", "waypoints"), optional=("interpolation",))
    interp = _interpolation(f)
    times: list[float] = []
    q1s: list[float] = []
    q2s: list[float] = []
    for wp in f.get("waypoints").sequence(min_len=1):
        wf = wp.mapping(required=("t", "q1", "q2"))
        times.append(_time(wf, times))
        q1s.append(_mm(wf, "q1"))
        q2s.append(_mm(wf, "q2"))
    return Piecewise.from_waypoints(times, q1s, q2s, interp)  # type: ignore[arg-type]


def _parse_polar(node: Node) -> Trajectory:
    f = node.mapping(required=("kind", "waypoints"), optional=("interpolation",))
    interp = _interpolation(f)
    times: list[float] = []
    dist: list[float] = []
    bearing: list[float] = []
    for wp in f.get("waypoints").sequence(min_len=1):
        wf = wp.mapping(required=("t", "distance", "bearing_deg"))
        times.append(_time(wf, times))
        dist.append(wf.get("distance").as_float(lo=0.0, hi=1000.0, unit="mm"))
        bearing.append(math.radians(wf.get("bearing_deg").as_float(lo=-180.0, hi=180.0,
                                                                   unit="degrees")))
    return Polar.from_waypoints(times, dist, bearing, interp)  # type: ignore[arg-type]


def _mm(f: Fields, key: str) -> float:
    v = f.get(key).as_float(unit="mm")
    if abs(v) > 1000.0:
        raise f.get(key).error(f"expected a position within ±1000 mm, got {v}")
    return v


def _time(f: Fields, earlier: list[float]) -> float:
    t = f.get("t").as_float(lo=0.0, unit="s")
    if earlier and t <= earlier[-1]:
        raise f.get("t").error(f"times must increase: {t} s follows {earlier[-1]} s")
    return t


def _interpolation(f: Fields) -> str:
    return f.get("interpolation").as_str(choices=("linear", "smooth")) if "interpolation" in f \
        else "linear"


# -- reflectance ----------------------------------------------------------------------------------


def _lam(node: Node) -> float:
    return node.as_float(lo=0.0, lo_open=True, hi=10.0, unit="reflectance gain, 1 = white paper")


def parse_reflectance(node: Node) -> Reflectance:
    kind = node.mapping(required=("kind",), optional=(
        "kind", "value", "before", "after", "t_s", "rise_s", "interpolation", "keyframes")
    ).get("kind").as_str(choices=("constant", "step", "keyframes"))
    if kind == "constant":
        f = node.mapping(required=("kind", "value"))
        return ConstantReflectance(_lam(f.get("value")))
    if kind == "step":
        f = node.mapping(required=("kind", "before", "after", "t_s"), optional=("rise_s",))
        rise = f.get("rise_s").as_float(lo=0.0, unit="s") if "rise_s" in f else 0.0
        return StepReflectance(before=_lam(f.get("before")), after=_lam(f.get("after")),
                               t_step=f.get("t_s").as_float(lo=0.0, unit="s"), rise_s=rise)
    f = node.mapping(required=("kind", "keyframes"), optional=("interpolation",))
    interp = _interpolation(f)
    times: list[float] = []
    vals: list[float] = []
    for kf in f.get("keyframes").sequence(min_len=1):
        kff = kf.mapping(required=("t", "lambda"))
        times.append(_time(kff, times))
        vals.append(_lam(kff.get("lambda")))
    return KeyframeReflectance(Interp1(times, vals, interp))  # type: ignore[arg-type]


# -- object shape ---------------------------------------------------------------------------------

_OBJECT_KEYS: dict[str, tuple[str, ...]] = {
    "cylinder": ("radius",),
    "plane": (),
    "edge": ("opening_deg", "bisector_deg", "face_length"),
    "sphere_specular": ("radius", "lobe_deg", "diffuse_fraction"),
    "two_cylinders": ("radius", "radii", "separation", "axis_deg"),
}
#: largest radius accepted, mm (a cylinder of 1 km is a plane to any gripper)
MAX_RADIUS_MM = 1.0e6


def _radius(node: Node) -> float:
    return node.as_float(lo=0.0, lo_open=True, hi=MAX_RADIUS_MM, unit="mm")


def parse_object(node: Node) -> Shape | None:
    """The ``object:`` section: the shape the trajectory places (:mod:`psn_daemon.sim.objects`).
    ``{kind: cylinder}`` without a radius is the config's cylinder (returns None)."""
    all_keys = sorted({k for keys in _OBJECT_KEYS.values() for k in keys})
    kind = node.mapping(required=("kind",), optional=("kind", *all_keys)).get("kind").as_str(
        choices=OBJECT_KINDS)
    f = node.mapping(required=("kind",), optional=_OBJECT_KEYS[kind])
    if kind == "cylinder":
        return Cylinder(_radius(f.get("radius"))) if "radius" in f else None
    if kind == "plane":
        return Plane()
    if kind == "edge":
        e = Edge()
        return Edge(
            opening_deg=(f.get("opening_deg").as_float(lo=1.0, hi=179.0, unit="degrees")
                         if "opening_deg" in f else e.opening_deg),
            bisector_deg=(f.get("bisector_deg").as_float(lo=-360.0, hi=360.0, unit="degrees")
                          if "bisector_deg" in f else e.bisector_deg),
            face_length=(f.get("face_length").as_float(lo=0.0, lo_open=True, hi=1000.0, unit="mm")
                         if "face_length" in f else e.face_length))
    if kind == "sphere_specular":
        sp = SphereSpecular()
        return SphereSpecular(
            radius=_radius(f.get("radius")) if "radius" in f else sp.radius,
            lobe_deg=(f.get("lobe_deg").as_float(lo=0.5, hi=90.0, unit="degrees")
                      if "lobe_deg" in f else sp.lobe_deg),
            diffuse_fraction=(f.get("diffuse_fraction").as_float(lo=0.0, hi=1.0, unit="fraction")
                              if "diffuse_fraction" in f else sp.diffuse_fraction))
    tc = TwoCylinders()
    if "radius" in f and "radii" in f:
        raise f.get("radii").error("give either radius (both cylinders) or radii, not both")
    if "radii" in f:
        rn = f.get("radii")
        radii = tuple(_radius(x) for x in rn.sequence())
        if len(radii) != 2:
            raise rn.error(f"expected a list of 2 radii (mm), got {len(radii)}")
    elif "radius" in f:
        r = _radius(f.get("radius"))
        radii = (r, r)
    else:
        radii = tc.radii
    sep = (f.get("separation").as_float(lo=0.0, lo_open=True, hi=1000.0, unit="mm")
           if "separation" in f else tc.separation)
    axis = (f.get("axis_deg").as_float(lo=-360.0, hi=360.0, unit="degrees")
            if "axis_deg" in f else tc.axis_deg)
    return TwoCylinders(radii=(radii[0], radii[1]), separation=sep, axis_deg=axis)


# -- truth model ----------------------------------------------------------------------------------

_FIG2_KEYS = ("angle_exponent", "angle_knee_deg", "angle_knee_width_deg", "near_field_mm",
              "distance_bias", "distance_bias_ref_mm", "distance_bias_scale_mm")
_COMMON_TRUTH_KEYS = ("kind", "noise_rms_mv", "adc_lsb_mv", "adc_full_scale_mv", "betas")


def parse_truth(node: Node) -> TruthParams:
    f0 = node.mapping(optional=(*_COMMON_TRUTH_KEYS, *_FIG2_KEYS))
    kind = f0.get("kind").as_str(choices=("fig2", "eq1")) if "kind" in f0 else "fig2"
    if kind == "eq1":
        for k in _FIG2_KEYS:
            if k in f0:
                raise f0.get(k).error("only allowed with kind: fig2 (kind eq1 is exactly eq. (1))")
    f = f0
    kw: dict[str, Any] = {"kind": kind}
    limits: dict[str, tuple[float, float | None, str]] = {
        "noise_rms_mv": (0.0, 1000.0, "mV rms"), "adc_lsb_mv": (0.0, 1000.0, "mV"),
        "adc_full_scale_mv": (1.0, 1e6, "mV"), "angle_exponent": (0.1, 10.0, "dimensionless"),
        "angle_knee_deg": (1.0, 90.0, "degrees"), "angle_knee_width_deg": (0.1, 45.0, "degrees"),
        "near_field_mm": (0.0, 100.0, "mm"), "distance_bias": (0.0, 0.5, "relative"),
        "distance_bias_ref_mm": (0.0, 1000.0, "mm"), "distance_bias_scale_mm": (1.0, 1000.0, "mm"),
    }
    for key, (lo, hi, unit) in limits.items():
        if key in f:
            kw[key] = f.get(key).as_float(lo=lo, hi=hi, unit=unit)
    if "near_field_mm" in kw and kw["near_field_mm"] == 0.0:
        raise f.get("near_field_mm").error("expected a value > 0 mm")
    if (bn := f.opt("betas")) is not None:
        names = list(bn.value) if isinstance(bn.value, dict) else []
        bf = bn.mapping(optional=[str(n) for n in names])
        betas: dict[str, tuple[float, float, float, float]] = {}
        for n in names:
            b = bf.get(str(n))
            vals = b.as_floats(4)
            if vals[0] <= 0 or vals[1] <= 0 or vals[2] < 0:
                raise b.error(f"expected [beta1 > 0, beta2 > 0, beta3 >= 0, beta4 mm], got {list(vals)}")
            betas[str(n)] = vals  # type: ignore[assignment]
        kw["betas"] = betas
    return TruthParams(**kw)
