"""Load and validate a psn YAML config into :class:`~psn_daemon.config.types.PsnConfig`.

The format is documented in docs/config.md and in ``config/psn4.yaml``. Every error is a
:class:`~psn_daemon.errors.ConfigError` naming the file, the key path and what was expected.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from psn_daemon.config.types import (
    DEFAULT_ITERATE_ABOVE_MM,
    N_STATE,
    CylinderConfig,
    FilterConfig,
    ProcessNoise,
    PsnConfig,
    SensorConfig,
)
from psn_daemon.config.validate import Fields, Node, load_yaml, loads_yaml

CONFIG_SPEC = "psn-config/1"
CALIBRATION_SPEC = "psn-calibration/1"

#: The paper's tuning (Sec. 3): Q = diag(1, 2, 0.1, 0.5, 0.001) per step and R = I (mV²).
#: The paper gives Q per filter step but not its step rate; we assume it ran at the 1 kHz the
#: paper asks of the PSN (Sec. 1), so at 1 kHz this preset reproduces the paper's Q exactly.
PAPER_Q_PER_STEP: tuple[float, float, float, float, float] = (1.0, 2.0, 0.1, 0.5, 0.001)
PAPER_STEP_RATE_HZ = 1000.0
PAPER_R = 1.0

#: Optional top-level sections parsed by other modules: name -> "module:function".
#: Each function takes the section's :class:`Node` and returns a frozen dataclass.
SECTION_PARSERS: dict[str, str] = {
    "board": "psn_daemon.config.board:parse_board",
    "stream": "psn_daemon.config.stream:parse_stream",
    "record": "psn_daemon.config.record:parse_record",
    "rerun": "psn_daemon.config.rerun:parse_rerun",
    "supervisor": "psn_daemon.config.supervisor:parse_supervisor",
    "zenoh": "psn_daemon.config.zenoh:parse_zenoh",
}

_CORE_KEYS = ("spec", "object", "sensors", "filter", "calibration")


def load_config(path: str | Path) -> PsnConfig:
    """Read, validate and return the config at ``path``."""
    p = Path(path)
    raw = load_yaml(p)
    text = p.read_text(encoding="utf-8")
    return parse_config(raw, source=str(p), text=text, base_dir=p.parent)


_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


def loads_config(text: str, source: str = "<string>", base_dir: Path | None = None) -> PsnConfig:
    """Validate a config given as YAML text (used by replay, where the config is recorded)."""
    raw = loads_yaml(text, source)
    return parse_config(raw, source=source, text=text, base_dir=base_dir or Path.cwd())


def parse_config(raw: Any, *, source: str, text: str = "", base_dir: Path) -> PsnConfig:
    root = Node(raw, source)
    f = root.mapping(required=("object", "sensors", "filter"),
                     optional=(*_CORE_KEYS, *SECTION_PARSERS))
    if "spec" in f:
        spec = f.get("spec").as_str()
        if spec != CONFIG_SPEC:
            raise f.get("spec").error(f"expected {CONFIG_SPEC!r}, got {spec!r}")
    obj = _parse_object(f.get("object"))
    calib: dict[str, dict[str, float]] = {}
    if (cal := f.opt("calibration")) is not None:
        cal_path = Path(cal.as_str())
        if not cal_path.is_absolute():
            cal_path = base_dir / cal_path
        calib = load_calibration(cal_path)
    sensors = _parse_sensors(f.get("sensors"), calib)
    filt = _parse_filter(f.get("filter"), tuple(s.name for s in sensors))
    sections: dict[str, Any] = {}
    for name, target in SECTION_PARSERS.items():
        mod_name, func_name = target.split(":")
        parser: Callable[[Node], Any] = getattr(importlib.import_module(mod_name), func_name)
        sections[name] = parser(f.get(name, {}))
    return PsnConfig(object=obj, sensors=sensors, filter=filt, source=source, text=text,
                     sections=sections)


#: ``object.model`` values (psn_daemon.model.objects.MODEL_KINDS) and the keys each allows
#: beyond ``model``, ``radius``, ``shape`` and ``surface``
_OBJECT_MODELS: dict[str, tuple[str, ...]] = {
    "cylinder": (),
    "cylinder_radius": ("radius_range", "radius_sigma", "radius_psd", "theta_max_deg"),
    "plane": ("theta_max_deg",),
    "corner": ("theta_max_deg", "corner_angle_deg"),
}
_OBJECT_KEYS = ("model", "radius", "shape", "surface", "radius_range", "radius_sigma",
                "radius_psd", "theta_max_deg", "corner_angle_deg", "candidates")
#: the candidates of an object section that names no model, radius or shape (recognition
#: between a cylinder of unknown radius and a flat surface; psn_daemon.estimation.bank)
DEFAULT_CANDIDATES = ("cylinder_radius", "plane")


def _radius_mm(r: Node, what: str = "a radius") -> float:
    radius = r.as_float(lo=0.0, lo_open=True, unit="mm")
    if radius < 1.0 or radius > 500.0:
        hint = " (it looks like metres; radii are in mm)" if radius < 1.0 else ""
        raise r.error(f"expected {what} between 1 and 500 mm, got {radius}{hint}")
    return radius


def _parse_object(node: Node) -> CylinderConfig:
    f = node.mapping(optional=_OBJECT_KEYS)
    cands: tuple[str, ...] = ()
    if "candidates" in f:
        if "model" in f:
            raise f.get("model").error("model pins the object; candidates lists the models "
                                       "to recognise it among: give one of them")
        items = f.get("candidates").sequence(min_len=1)
        cands = tuple(it.as_str(choices=_OBJECT_MODELS) for it in items)
        if len(set(cands)) != len(cands):
            raise f.get("candidates").error(f"a model is listed twice: {list(cands)}")
    elif not any(k in f for k in ("model", "radius", "shape")):
        cands = DEFAULT_CANDIDATES
    if len(cands) == 1:
        return _parse_object_model(f, cands[0], set(_OBJECT_MODELS[cands[0]]))
    if not cands:
        model = f.get("model").as_str(choices=_OBJECT_MODELS) if "model" in f else "cylinder"
        return _parse_object_model(f, model, set(_OBJECT_MODELS[model]))
    # several candidates: every candidate's keys, parsed once; the first names the model
    allowed = {k for c in cands for k in _OBJECT_MODELS[c]}
    obj = _parse_object_model(f, "cylinder_radius", allowed)
    theta = _parse_object_model(f, "plane", allowed).theta_max_deg
    corner = _parse_object_model(f, "corner", allowed).corner_angle_deg
    return dataclasses.replace(obj, model=cands[0], theta_max_deg=theta,
                               corner_angle_deg=corner, candidates=cands)


def _parse_object_model(f: Fields, model: str, allowed: set[str]) -> CylinderConfig:
    """The object section as ``model`` with the keys ``allowed`` beyond the common ones."""
    if "shape" in f:
        shape = f.get("shape").as_str(choices=("cylinder",))
        if model in ("plane", "corner"):
            raise f.get("shape").error(f"shape {shape!r} contradicts model {model!r}; drop "
                                       "shape")
    for k in _OBJECT_KEYS[4:-1]:
        if k in f and k not in allowed:
            users = [m for m, ks in _OBJECT_MODELS.items() if k in ks]
            raise f.get(k).error(f"only with model: {users[0]} (this object's model is "
                                 f"{model!r})")
    surface = f.get("surface").as_str() if "surface" in f else ""
    if model == "cylinder":
        if "radius" not in f:
            raise f.get("radius").error("missing required key (model: cylinder needs its "
                                        "radius; model: cylinder_radius estimates it)")
        return CylinderConfig(radius=_radius_mm(f.get("radius")), surface=surface)
    theta_max = 65.0
    if "theta_max_deg" in f:
        theta_max = f.get("theta_max_deg").as_float(lo=0.0, lo_open=True, hi=85.0, unit="deg")
    if model in ("plane", "corner"):
        angle = 90.0
        if "corner_angle_deg" in f:
            angle = f.get("corner_angle_deg").as_float(lo=30.0, hi=170.0, unit="deg")
        radius = _radius_mm(f.get("radius")) if "radius" in f else 45.0
        return CylinderConfig(radius=radius, surface=surface, model=model,
                              theta_max_deg=theta_max, corner_angle_deg=angle)
    lo, hi = 10.0, 80.0
    if "radius_range" in f:
        rn = f.get("radius_range")
        items = rn.sequence()
        if len(items) != 2:
            raise rn.error(f"expected [smallest, largest] radius in mm, got {len(items)} "
                           "numbers")
        lo, hi = (_radius_mm(it, "radii") for it in items)
        if not lo < hi:
            raise rn.error(f"expected the smallest radius first and below the largest, got "
                           f"[{lo}, {hi}]")
    radius = 0.5 * (lo + hi)
    if "radius" in f:
        radius = _radius_mm(f.get("radius"))
        if not lo <= radius <= hi:
            raise f.get("radius").error(f"expected the radius state's start within "
                                        f"radius_range [{lo}, {hi}] mm, got {radius}")
    sigma = 0.25 * (hi - lo)
    if "radius_sigma" in f:
        sigma = f.get("radius_sigma").as_float(lo=0.0, lo_open=True, unit="mm")
    psd = 1.0
    if "radius_psd" in f:
        psd = f.get("radius_psd").as_float(lo=0.0, unit="mm²/s")
    return CylinderConfig(radius=radius, surface=surface, model=model, radius_range=(lo, hi),
                          radius_sigma=sigma, radius_psd=psd, theta_max_deg=theta_max)


_SENSOR_KEYS = ("name", "x", "y", "alpha_deg", "beta1", "beta2", "beta3", "beta4", "noise_var")


def _parse_sensors(node: Node, calib: dict[str, dict[str, float]]) -> tuple[SensorConfig, ...]:
    items = node.sequence(min_len=1)
    sensors: list[SensorConfig] = []
    seen: dict[str, str] = {}
    for it in items:
        name_node = it.mapping(optional=_SENSOR_KEYS).get("name")
        name = name_node.as_str()
        if not _NAME_RE.match(name):
            # Names head CSV columns and rerun paths: no spaces, commas or slashes.
            raise name_node.error(f"expected a name of letters, digits, '_', '-' or '.', "
                                  f"got {name!r}")
        cal = calib.get(name, {})
        required = ["name", "x", "y", "alpha_deg"]
        required += [k for k in ("beta1", "beta2", "beta3", "beta4") if k not in cal]
        f = it.mapping(required=required, optional=_SENSOR_KEYS)
        if name in seen:
            raise name_node.error(f"duplicate sensor name {name!r} (first used at {seen[name]})")
        seen[name] = name_node.key
        sensors.append(_parse_sensor(f, name, cal))
    unused = set(calib) - set(seen)
    if unused:
        raise node.error(f"calibration names sensors not in the config: {', '.join(sorted(unused))}")
    return tuple(sensors)


def _parse_sensor(f: Fields, name: str, cal: dict[str, float]) -> SensorConfig:
    x = f.get("x").as_float(lo=-1000, unit="mm")
    y = f.get("y").as_float(lo=-1000, unit="mm")
    for key, v in (("x", x), ("y", y)):
        if abs(v) > 1000:
            raise f.get(key).error(f"expected |{key}| <= 1000 mm, got {v}")
    alpha_deg = f.get("alpha_deg").as_float(lo=-360.0, hi=360.0, unit="degrees")

    def beta(k: str, **kw: Any) -> float:
        # The calibration file, when the config names one, overrides the config's own values.
        if k in cal:
            return cal[k]
        return f.get(k).as_float(**kw)

    b1 = beta("beta1", lo=0.0, lo_open=True, unit="mV·mm^beta2")
    b2 = beta("beta2", lo=0.0, lo_open=True, hi=10.0, unit="dimensionless")   # 1/d^2 is typical
    b3 = beta("beta3", lo=0.0, unit="dimensionless")
    b4 = beta("beta4", lo=-100.0, unit="mm")
    if b3 > 1.5:
        raise f.get("beta3", b3).error(
            f"expected beta3 <= 1.5 so that cos(beta3*theta) stays positive for |theta| < 60°, got {b3}")
    if "noise_var" in cal:
        noise_var = cal["noise_var"]
    elif "noise_var" in f:
        noise_var = f.get("noise_var").as_float(lo=0.0, lo_open=True, unit="mV²")
    else:
        noise_var = 1.0
    return SensorConfig(name=name, x=x, y=y, alpha=math.radians(alpha_deg),
                        beta=(b1, b2, b3, b4), noise_var=noise_var)


_FILTER_KEYS = ("preset", "rate_hz", "Q", "R", "x0", "P0", "gate_mahalanobis2", "max_gap_s",
                "update", "reacquire_after")
#: filter keys whose work the ``supervisor:`` section does: named in the error, with what to use
_MOVED_KEYS = {"reacquire_after": "supervisor.lost_after (the supervisor acquires the object "
                                  "again from the data)"}


def _parse_filter(node: Node, sensor_names: tuple[str, ...]) -> FilterConfig:
    n_sensors = len(sensor_names)
    f = node.mapping(required=("rate_hz", "P0"), optional=_FILTER_KEYS)
    preset = f.get("preset").as_str(choices=("default", "paper")) if "preset" in f else "default"
    rate_hz = f.get("rate_hz").as_float(lo=1.0, hi=100_000.0, unit="Hz")
    if "Q" in f:
        q = _parse_q(f.get("Q"))
    elif preset == "paper":
        q = ProcessNoise(model="per_step", per_step=PAPER_Q_PER_STEP,
                         step_rate_hz=PAPER_STEP_RATE_HZ)
    else:
        raise f.get("Q", None).error("missing required key (or set preset: paper)")
    r: tuple[float, ...] | None = None
    if (rn := f.opt("R")) is not None:
        if isinstance(rn.value, list):
            r = rn.as_floats(n_sensors, lo=0.0, lo_open=True, unit="mV²")
        elif isinstance(rn.value, dict):
            rf = rn.mapping(required=sensor_names)
            r = tuple(rf.get(n).as_float(lo=0.0, lo_open=True, unit="mV²") for n in sensor_names)
        else:
            r = (rn.as_float(lo=0.0, lo_open=True, unit="mV²"),) * n_sensors
    elif preset == "paper":
        r = (PAPER_R,) * n_sensors
    # x0 is optional: the supervisor acquires the object from the data (docs/config.md)
    x0 = f.get("x0").as_floats(N_STATE) if "x0" in f else None
    p0 = f.get("P0").as_floats(N_STATE, lo=0.0, lo_open=True)
    gate = None
    if (g := f.opt("gate_mahalanobis2")) is not None:
        gate = g.as_float(lo=0.0, lo_open=True)
    max_gap = f.get("max_gap_s").as_float(lo=0.0, lo_open=True, unit="s") if "max_gap_s" in f \
        else 0.5
    iterations, tol_mm, iterate_above = 1, 1e-3, DEFAULT_ITERATE_ABOVE_MM
    if (un := f.opt("update")) is not None:
        uf = un.mapping(optional=("iterations", "tol_mm", "iterate_above_mm"))
        if "iterations" in uf:
            iterations = uf.get("iterations").as_int(lo=1, hi=50)
        if "tol_mm" in uf:
            tol_mm = uf.get("tol_mm").as_float(lo=0.0, lo_open=True, unit="mm")
        if "iterate_above_mm" in uf:
            iterate_above = uf.get("iterate_above_mm").as_float(lo=0.0, unit="mm")
    for key, instead in _MOVED_KEYS.items():
        if key in f:
            raise f.get(key).error(f"not a filter key; use {instead}")
    return FilterConfig(rate_hz=rate_hz, process_noise=q, r=r, x0=x0, p0=p0,  # type: ignore[arg-type]
                        gate_mahalanobis2=gate, max_gap_s=max_gap, preset=preset,
                        update_iterations=iterations, update_tol_mm=tol_mm,
                        update_iterate_above_mm=iterate_above)


def _parse_q(node: Node) -> ProcessNoise:
    model = node.mapping(required=("model",), optional=(
        "model", "accel_psd", "lambda_psd", "diag", "step_rate_hz")).get("model").as_str(
        choices=("cwna", "per_step"))
    if model == "cwna":
        f = node.mapping(required=("model", "accel_psd", "lambda_psd"))
        acc = f.get("accel_psd").as_floats(2, lo=0.0, unit="mm²/s³")
        lam = f.get("lambda_psd").as_float(lo=0.0, unit="1/s")
        return ProcessNoise(model="cwna", accel_psd=acc, lambda_psd=lam)  # type: ignore[arg-type]
    f = node.mapping(required=("model", "diag"), optional=("step_rate_hz",))
    diag = f.get("diag").as_floats(N_STATE, lo=0.0)
    rate = (f.get("step_rate_hz").as_float(lo=0.0, lo_open=True, unit="Hz")
            if "step_rate_hz" in f else PAPER_STEP_RATE_HZ)
    return ProcessNoise(model="per_step", per_step=diag, step_rate_hz=rate)  # type: ignore[arg-type]


#: Ranges a calibration file's betas must lie in (the config's own checks, see _parse_sensor).
_CAL_BETA_RANGES: dict[str, dict[str, Any]] = {
    "beta1": {"lo": 0.0, "lo_open": True, "unit": "mV·mm^beta2"},
    "beta2": {"lo": 0.0, "lo_open": True, "hi": 10.0, "unit": "dimensionless"},
    "beta3": {"lo": 0.0, "hi": 1.5, "unit": "dimensionless"},
    "beta4": {"lo": -100.0, "unit": "mm"},
}


def load_calibration(path: str | Path) -> dict[str, dict[str, float]]:
    """Read a calibration file (``spec: psn-calibration/1``) into {sensor: {beta1..4, noise_var}}.

    Written by ``psn-daemon calibrate``; the config names it under ``calibration:`` and its
    values override the config's own ``beta1..beta4`` and ``noise_var``.
    """
    root = Node(load_yaml(path), str(path))
    f = root.mapping(required=("spec", "sensors"), optional=("spec", "sensors", "fit"))
    spec = f.get("spec").as_str()
    if spec != CALIBRATION_SPEC:
        raise f.get("spec").error(f"expected {CALIBRATION_SPEC!r}, got {spec!r}")
    sensors = f.get("sensors")
    out: dict[str, dict[str, float]] = {}
    names = sensors.mapping(optional=sensors.value.keys() if isinstance(sensors.value, dict) else ())
    for name in sensors.value:
        sf = names.get(name).mapping(required=("beta1", "beta2", "beta3", "beta4"),
                                     optional=("noise_var", "stderr", "n_points"))
        vals = {k: sf.get(k).as_float(**kw) for k, kw in _CAL_BETA_RANGES.items()}
        if "noise_var" in sf:
            vals["noise_var"] = sf.get("noise_var").as_float(lo=0.0, lo_open=True, unit="mV²")
        out[str(name)] = vals
    return out
