"""A calibration sweep (paper Sec. 2.2) and its CSV format.

A sweep is, per sensor, the cylinder centre in that sensor's frame ``(u, w)`` (mm: ``u``
lateral, ``w`` range along the line of sight, the paper's q1 and q3) and the sensor's signal
in mV (unity-gain referred). The CSV format, documented in docs/calibration.md::

    # psn-sweep/1
    # full_scale_mv: 5000        (flags, only needed when the rows carry raw counts)
    # adc_bits: 12
    # gains: [1, 4, 16, 64]
    sensor,u,w,signal
    s1,-45,0,0.0
    ...

Columns: ``sensor`` always; the position either as ``u,w`` (sensor frame) or ``q1,q2`` (the
gripper frame G, transformed into each sensor's frame by ^Si T_G of the config); the reading
either as ``signal`` (mV) or as ``count,gain_idx`` (raw ADC count and the gain index of the
board's gain schedule), converted by :func:`counts_to_mv`. An optional ``saturated`` column
(0/1) flags readings the board reported as clipped; with ``signal`` columns, the flag
``# saturation_mv: X`` marks every signal >= X mV as clipped too. Lines starting with ``#`` are comments;
``# key: value`` comments before the header set the flags above.
"""

from __future__ import annotations

import csv
import io
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import InputError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

SWEEP_SPEC = "psn-sweep/1"
_FLAG_KEYS = ("full_scale_mv", "adc_bits", "gains", "saturation_mv")
_ADC_KEYS = ("full_scale_mv", "adc_bits", "gains")


@dataclass(frozen=True, eq=False)
class SensorSweep:
    """One sensor's sweep: centre positions in its frame S_i (mm) and signals (mV)."""

    name: str
    u: FloatArray          # mm, lateral offset of the cylinder centre
    w: FloatArray          # mm, range of the centre along the line of sight
    signal: FloatArray     # mV, unity-gain referred; NaN where the reading was not a number
    saturated: BoolArray   # the reading was clipped (ADC full scale at the lowest gain)

    def __post_init__(self) -> None:
        n = self.u.shape
        if not (self.w.shape == n and self.signal.shape == n and self.saturated.shape == n):
            raise ValueError("sweep arrays must have equal shapes")

    @property
    def n(self) -> int:
        return int(self.u.size)


@dataclass(frozen=True, eq=False)
class Sweep:
    """A whole sweep, one :class:`SensorSweep` per sensor, in the order they first appear."""

    sensors: tuple[SensorSweep, ...]
    source: str = "<memory>"

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sensors)

    def __getitem__(self, name: str) -> SensorSweep:
        for s in self.sensors:
            if s.name == name:
                return s
        raise KeyError(name)


@dataclass(frozen=True)
class AdcFlags:
    """How raw counts map to mV: ``full_scale_mv`` is the ADC input range in mV at the ADC,
    ``adc_bits`` its resolution and ``gains`` the (dimensionless) gain of each gain index."""

    full_scale_mv: float
    adc_bits: int
    gains: tuple[float, ...]


def counts_to_mv(count: FloatArray, gain_idx: NDArray[np.int64], flags: AdcFlags
                 ) -> tuple[FloatArray, BoolArray]:
    """Raw counts to unity-gain-referred mV: ``count * full_scale_mv / 2**adc_bits / gain``.

    Returns the signal and a saturation mask (count at the top code ``2**adc_bits - 1``).
    """
    top = 2 ** flags.adc_bits - 1
    gains = np.asarray(flags.gains, dtype=float)
    mv = count * (flags.full_scale_mv / 2 ** flags.adc_bits) / gains[gain_idx]
    return mv, count >= top


def read_sweep_csv(path: str | Path, cfg: PsnConfig) -> Sweep:
    """Read a sweep CSV (module docstring) for the sensors of ``cfg``.

    ``cfg`` supplies the mounting poses when the positions are in G (``q1,q2``) and the set of
    valid sensor names. Every format error is an :class:`InputError` naming the file and line.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot read sweep ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}: not a text file ({exc.reason})") from exc
    return parse_sweep_csv(text, cfg, source=str(p))


def parse_sweep_csv(text: str, cfg: PsnConfig, source: str = "<string>") -> Sweep:
    """Parse sweep CSV text; see :func:`read_sweep_csv`."""
    flags: dict[str, object] = {}
    lines = text.splitlines()
    header_idx = None
    for i, line in enumerate(lines):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            body = s[1:].strip()
            key, sep, val = body.partition(":")
            if sep and key.strip() in _FLAG_KEYS:
                try:
                    flags[key.strip()] = yaml.safe_load(val)
                except yaml.YAMLError as exc:
                    raise InputError(f"{source}:{i + 1}: cannot parse flag {key.strip()!r}: {exc}"
                                     ) from exc
            elif body.startswith("psn-sweep/") and body != SWEEP_SPEC:
                raise InputError(f"{source}:{i + 1}: expected {SWEEP_SPEC}, got {body}")
            continue
        header_idx = i
        break
    if header_idx is None:
        raise InputError(f"{source}: no header line (expected e.g. 'sensor,u,w,signal')")
    header = [h.strip() for h in next(csv.reader([lines[header_idx]]))]
    col = {h: j for j, h in enumerate(header)}
    where = f"{source}:{header_idx + 1}"
    if len(col) != len(header):
        raise InputError(f"{where}: duplicate column in header {header}")
    if "sensor" not in col:
        raise InputError(f"{where}: the header needs a 'sensor' column, got {header}")
    if {"u", "w"} <= col.keys():
        frame, pos_cols = "sensor", ("u", "w")
    elif {"q1", "q2"} <= col.keys():
        frame, pos_cols = "gripper", ("q1", "q2")
    else:
        raise InputError(f"{where}: the header needs position columns 'u,w' (sensor frame, mm) "
                         f"or 'q1,q2' (gripper frame, mm), got {header}")
    if "signal" in col:
        use_counts = False
        val_cols: tuple[str, ...] = ("signal",)
    elif {"count", "gain_idx"} <= col.keys():
        use_counts = True
        val_cols = ("count", "gain_idx")
    else:
        raise InputError(f"{where}: the header needs 'signal' (mV) or 'count,gain_idx' columns, "
                         f"got {header}")
    known = {"sensor", *pos_cols, *val_cols, "saturated"}
    extra = [h for h in header if h not in known]
    if extra:
        raise InputError(f"{where}: unknown column(s) {', '.join(extra)}; allowed: "
                         f"{', '.join(sorted(known))}")
    adc = _adc_flags(flags, source) if use_counts else None
    sat_mv = flags.get("saturation_mv")
    if sat_mv is not None and (isinstance(sat_mv, bool) or not isinstance(sat_mv, int | float)
                               or not sat_mv > 0):
        raise InputError(f"{source}: saturation_mv must be a positive number of mV, got {sat_mv!r}")

    cfg_names = set(cfg.sensor_names)
    rows: dict[str, list[tuple[float, float, float, float, bool]]] = {}
    reader = csv.reader(io.StringIO("\n".join(lines[header_idx + 1:])))
    for k, rec in enumerate(reader):
        lineno = header_idx + 2 + k
        if not rec or all(not f.strip() for f in rec) or rec[0].lstrip().startswith("#"):
            continue
        if len(rec) != len(header):
            raise InputError(f"{source}:{lineno}: expected {len(header)} fields, got {len(rec)}")
        name = rec[col["sensor"]].strip()
        if name not in cfg_names:
            raise InputError(f"{source}:{lineno}: sensor {name!r} is not in the config "
                             f"(sensors: {', '.join(cfg.sensor_names)})")
        a = _num(rec[col[pos_cols[0]]], source, lineno, pos_cols[0])
        b = _num(rec[col[pos_cols[1]]], source, lineno, pos_cols[1])
        v0 = _num(rec[col[val_cols[0]]], source, lineno, val_cols[0])
        v1 = _num(rec[col[val_cols[1]]], source, lineno, val_cols[1]) if use_counts else 0.0
        if use_counts:
            assert adc is not None
            if not (math.isfinite(v1) and v1 == int(v1) and 0 <= v1 < len(adc.gains)):
                raise InputError(f"{source}:{lineno}: gain_idx must be an integer 0..{len(adc.gains) - 1}"
                                 f", got {rec[col['gain_idx']].strip()!r}")
        sat = False
        if "saturated" in col:
            sv = rec[col["saturated"]].strip().lower()
            if sv not in ("0", "1", "true", "false"):
                raise InputError(f"{source}:{lineno}: saturated must be 0 or 1, got {sv!r}")
            sat = sv in ("1", "true")
        rows.setdefault(name, []).append((a, b, v0, v1, sat))
    if not rows:
        raise InputError(f"{source}: the sweep has no data rows")

    by_name = {s.name: s for s in cfg.sensors}
    out: list[SensorSweep] = []
    for name, rs in rows.items():
        arr = np.array([r[:4] for r in rs], dtype=float)
        sat = np.array([r[4] for r in rs], dtype=bool)
        a, b = arr[:, 0], arr[:, 1]
        if frame == "gripper":
            t = by_name[name].transform()
            u = t[0, 0] * a + t[0, 1] * b + t[0, 2]
            w = t[1, 0] * a + t[1, 1] * b + t[1, 2]
        else:
            u, w = a, b
        if use_counts:
            assert adc is not None
            sig, top = counts_to_mv(arr[:, 2], arr[:, 3].astype(np.int64), adc)
            sat = sat | top
        else:
            sig = arr[:, 2]
        if sat_mv is not None:
            sat = sat | (np.isfinite(sig) & (sig >= float(sat_mv)))
        out.append(SensorSweep(name=name, u=u, w=w, signal=sig, saturated=sat))
    return Sweep(sensors=tuple(out), source=source)


def _num(field: str, source: str, lineno: int, column: str) -> float:
    s = field.strip()
    try:
        return float(s)
    except ValueError:
        raise InputError(f"{source}:{lineno}: column {column!r}: expected a number, got {s!r}") from None


def _adc_flags(flags: dict[str, object], source: str) -> AdcFlags:
    missing = [k for k in _ADC_KEYS if k not in flags]
    if missing:
        raise InputError(f"{source}: rows carry raw counts, so the header comments must give "
                         f"{', '.join('# ' + k + ': ...' for k in missing)}")
    fs, bits, gains = flags["full_scale_mv"], flags["adc_bits"], flags["gains"]
    if isinstance(fs, bool) or not isinstance(fs, int | float) or not fs > 0:
        raise InputError(f"{source}: full_scale_mv must be a positive number of mV, got {fs!r}")
    if isinstance(bits, bool) or not isinstance(bits, int) or not 1 <= bits <= 32:
        raise InputError(f"{source}: adc_bits must be an integer 1..32, got {bits!r}")
    if (not isinstance(gains, list) or not gains
            or not all(isinstance(g, int | float) and not isinstance(g, bool) and g > 0 for g in gains)):
        raise InputError(f"{source}: gains must be a list of positive numbers, got {gains!r}")
    return AdcFlags(full_scale_mv=float(fs), adc_bits=bits, gains=tuple(float(g) for g in gains))


def sweep_from_arrays(names: Sequence[str], u: Iterable[FloatArray], w: Iterable[FloatArray],
                      signal: Iterable[FloatArray], *, saturation_mv: float | None = None,
                      source: str = "<memory>") -> Sweep:
    """Build a :class:`Sweep` from per-sensor arrays (sensor frame, mm; mV). Signals at or
    above ``saturation_mv`` (if given) are marked saturated."""
    out = []
    for name, uu, ww, ss in zip(names, u, w, signal, strict=True):
        uu, ww, ss = (np.asarray(x, dtype=float).ravel() for x in (uu, ww, ss))
        sat = np.zeros(uu.shape, bool) if saturation_mv is None else (
            np.isfinite(ss) & (ss >= saturation_mv))
        out.append(SensorSweep(name=name, u=uu, w=ww, signal=ss, saturated=sat))
    return Sweep(sensors=tuple(out), source=source)


def write_sweep_csv(sweep: Sweep, path: str | Path, comment: str = "") -> None:
    """Write ``sweep`` as ``sensor,u,w,signal,saturated`` CSV (sensor frame, mm, mV), atomically."""
    buf = io.StringIO()
    buf.write(f"# {SWEEP_SPEC}\n")
    for line in comment.splitlines():
        buf.write(f"# {line}\n")
    buf.write("sensor,u,w,signal,saturated\n")
    for s in sweep.sensors:
        for uu, ww, ss, sat in zip(s.u, s.w, s.signal, s.saturated, strict=True):
            buf.write(f"{s.name},{uu:.4f},{ww:.4f},{ss:.6g},{int(sat)}\n")
    atomic_write_text(Path(path), buf.getvalue())


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename, so a
    reader never sees a half-written file and a failure leaves no file behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
