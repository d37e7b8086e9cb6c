"""Programmatic sensor layouts and synthetic signals, for benchmarks and tests.

:func:`fan_config` builds a valid config (through the real loader) with m sensors in a row
across the palm, their lines of sight converging as in ``config/psn4.yaml``.
:func:`synthetic_signals` produces eq. (4)'s ``y = h(x) + v`` for an object moving as in the
paper's Sec. 4.3 (a sinusoid towards the PSN), with per-sample jitter of the timestamps.
Units: mm, s, mV.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from psn_daemon.config.loader import loads_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.model.measurement import SensorArray, measure


def fan_config(m: int, *, width_mm: float = 60.0, tilt_deg: float = 15.0, seed: int = 0,
               filter_overrides: dict[str, Any] | None = None, radius: float = 32.75) -> PsnConfig:
    """A config with ``m`` sensors spread over ``width_mm`` along G's x-axis at y = 0, looking
    along +y and tilted inwards by up to ``tilt_deg`` (the outermost), with per-sensor
    calibrations scattered like hand-made heads (seeded)."""
    rng = np.random.default_rng(seed)
    sensors = []
    for i in range(m):
        f = 0.0 if m == 1 else 2.0 * i / (m - 1) - 1.0       # -1 .. 1 across the palm
        sensors.append({
            "name": f"s{i + 1}",
            "x": round(f * width_mm / 2.0, 6),
            "y": 0.0,
            "alpha_deg": round(90.0 + f * tilt_deg, 6),
            "beta1": float(450000.0 * (1.0 + 0.02 * rng.standard_normal())),
            "beta2": float(2.0 + 0.01 * rng.standard_normal()),
            "beta3": float(1.0 + 0.02 * rng.standard_normal()),
            "beta4": float(5.0 + 0.3 * rng.standard_normal()),
            "noise_var": 1.0,
        })
    filt: dict[str, Any] = {
        "rate_hz": 1000.0,
        "Q": {"model": "cwna", "accel_psd": [2000.0, 2000.0], "lambda_psd": 0.01},
        "x0": [0.0, 0.0, 80.0, 0.0, 1.0],
        "P0": [400.0, 100.0, 400.0, 100.0, 0.25],
    }
    for k, v in (filter_overrides or {}).items():
        if v is None:
            filt.pop(k, None)          # None deletes a default (e.g. Q, to use preset: paper)
        else:
            filt[k] = v
    doc = {"spec": "psn-config/1", "object": {"radius": radius}, "sensors": sensors,
           "filter": filt}
    return loads_config(yaml.safe_dump(doc, sort_keys=False), source=f"<fan_config m={m}>")


def trajectory(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """True state at times ``t`` (s): the paper's Sec. 4.3 motion, 8 mm at 0.5 Hz towards the
    PSN about q2 = 80 mm, a slow 3 mm sideways sway, and lambda drifting from 0.9 to 1.1."""
    w = 2.0 * math.pi * 0.5
    ws = 2.0 * math.pi * 0.13
    x = np.empty((t.size, 5))
    x[:, 0] = 3.0 * np.sin(ws * t)
    x[:, 1] = 3.0 * ws * np.cos(ws * t)
    x[:, 2] = 80.0 + 8.0 * np.sin(w * t)
    x[:, 3] = 8.0 * w * np.cos(w * t)
    x[:, 4] = 0.9 + 0.2 * (0.5 - 0.5 * np.cos(0.05 * w * t))
    return x


def synthetic_signals(cfg: PsnConfig, n: int, *, rate_hz: float = 1000.0, noise_mv: float = 1.0,
                      jitter: float = 0.05, seed: int = 1
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """``(t, y, x_true)``: n sample times (s, jittered by ``jitter`` of a period), signals
    (n, m) in mV with Gaussian noise of ``noise_mv`` rms, and the true states (n, 5).

    Where the true geometry is out of the model's domain a sensor sees nothing: noise only.
    """
    rng = np.random.default_rng(seed)
    period = 1.0 / rate_hz
    t = np.arange(n) * period + rng.uniform(0.0, jitter * period, n)
    x_true = trajectory(t)
    return t, signals_for(cfg, x_true, noise_mv=noise_mv, rng=rng), x_true


def signals_for(cfg: PsnConfig, x_true: NDArray[np.float64], *, noise_mv: float = 1.0,
                rng: np.random.Generator | None = None) -> NDArray[np.float64]:
    """Eq. (4), ``y = h(x) + v``, (n, m) in mV, for true states ``x_true`` (n, 5); a sensor
    whose true geometry is out of the model's domain sees noise only."""
    rng = rng or np.random.default_rng(0)
    arr = SensorArray.from_config(cfg)
    y = np.empty((len(x_true), arr.m))
    for k in range(len(x_true)):
        y[k] = measure(x_true[k], arr).h
    return y + noise_mv * rng.standard_normal(y.shape)
