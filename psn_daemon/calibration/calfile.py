"""Write a fitted calibration as a ``spec: psn-calibration/1`` file, the format
:func:`psn_daemon.config.loader.load_calibration` reads and a config merges with
``calibration: file.yaml``.

Layout (documented in docs/calibration.md)::

    spec: psn-calibration/1
    sensors:
      s1:
        beta1: 452314.5        # mV * mm^beta2     eq. (1)
        beta2: 2.0002
        beta3: 1.0000
        beta4: 5.0011          # mm
        noise_var: 0.995       # mV^2: mean squared residual in the calibrated region
        stderr: {beta1: 232.9, beta2: 1.0e-4, beta3: 2.0e-5, beta4: 1.0e-3}
        n_points: 14377
    fit: {...}                 # how the fit was made and how well it fits (not read by the daemon)

The loader reads ``sensors.*.beta1..beta4`` and ``noise_var``; everything under ``fit`` is
metadata for people. The file is written atomically and is re-read through the loader before
it replaces anything, so a file the daemon cannot load is never left behind.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import yaml

from psn_daemon.calibration.fit import PARAM_NAMES, CalibrationResult, SensorFit
from psn_daemon.config.loader import CALIBRATION_SPEC, load_calibration
from psn_daemon.errors import CalibrationError, ConfigError


def calibration_document(result: CalibrationResult, *, sweep: str = "", config: str = "",
                         created: _dt.datetime | None = None) -> dict[str, Any]:
    """The calibration file's content as plain YAML-ready Python data."""
    o = result.options
    created = created or _dt.datetime.now(_dt.UTC)
    sensors: dict[str, Any] = {}
    meta: dict[str, Any] = {}
    for f in result.fits:
        sensors[f.name] = {
            **{k: _num(v) for k, v in zip(PARAM_NAMES, f.beta, strict=True)},
            "noise_var": _num(f.noise_var),
            "stderr": {k: _num(v) for k, v in zip(PARAM_NAMES, f.stderr, strict=True)},
            "n_points": int(f.n_points),
        }
        meta[f.name] = _sensor_meta(f)
    fit: dict[str, Any] = {
        "tool": "psn-daemon calibrate",
        "created_utc": created.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "sweep": sweep or result.source,
        "config": config,
        "model": "eq. (1) h = lambda*beta1/(d+beta4)^beta2*cos(beta3*theta), eq. (2) theta, d",
        "units": {"beta1": "mV*mm^beta2", "beta2": "1", "beta3": "1", "beta4": "mm",
                  "noise_var": "mV^2", "residuals": "mV (data - model)"},
        "radius_mm": _num(result.radius),
        "lambda": _num(o.lam),
        "loss": o.loss,
        "fit_region": o.fit_region,
        "calibrated_region": {"theta_max_deg": _num(o.theta_max_deg), "d_min_mm": _num(o.d_min_mm)},
        "sensors": meta,
    }
    return {"spec": CALIBRATION_SPEC, "sensors": sensors, "fit": fit}


def _sensor_meta(f: SensorFit) -> dict[str, Any]:
    return {
        "initial": {k: _num(v) for k, v in zip(PARAM_NAMES, f.initial, strict=True)},
        "f_scale_mv": _num(f.f_scale_mv),
        "nfev": f.nfev,
        "status": f.status,
        "message": f.message,
        "at_bound": list(f.at_bound),
        "screening": f.screening.as_dict(),
        "residuals": {k: {kk: _num(vv) for kk, vv in s.as_dict().items()}
                      for k, s in f.stats.items()},
        "correlation": [[round(float(c), 6) for c in row] for row in f.correlation],
    }


def _num(v: float) -> float | None:
    """A float for YAML; NaN (an empty region's statistics) becomes null."""
    v = float(v)
    return v if math.isfinite(v) else None


def write_calibration(result: CalibrationResult, path: str | Path, *, sweep: str = "",
                      config: str = "") -> Path:
    """Write ``result`` to ``path`` atomically (temporary file in the same folder, checked by
    :func:`load_calibration`, then renamed over ``path``). Returns the path written."""
    out = Path(path)
    doc = calibration_document(result, sweep=sweep, config=config)
    text = ("# psn sensor calibration, written by `psn-daemon calibrate` (see docs/calibration.md).\n"
            "# Use it from a config with a top-level line:  calibration: " + out.name + "\n"
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    except OSError as exc:
        raise CalibrationError(f"cannot write {out}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        try:
            load_calibration(tmp)
        except ConfigError as exc:   # a bug here, not the user's: never leave such a file
            raise CalibrationError(f"the calibration would not load back ({exc}); not written") from exc
        os.replace(tmp, out)
    except OSError as exc:
        raise CalibrationError(f"cannot write {out}: {exc.strerror or exc}") from exc
    finally:
        Path(tmp).unlink(missing_ok=True)
    return out
