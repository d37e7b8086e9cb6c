"""config/psn4.yaml's betas are the calibration (paper Sec. 2.2) of the simulated heads, not
the heads' own parameters: a sweep of the shipped calibration scenario's truth, fitted by the
product's fit, gives eq. (1) responses that agree with psn4's over the working range, while the
heads' own betas (truth: eq. (1) times Fig. 2-like errors) are several per cent off there."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from psn_daemon.calibration.fit import fit_sweep
from psn_daemon.calibration.sweep import sweep_from_arrays
from psn_daemon.config import load_config
from psn_daemon.model.sensor import sensor_response
from psn_daemon.sim.scenario import load_scenario
from psn_daemon.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
PSN4 = load_config(ROOT / "config" / "psn4.yaml")
SWEEP = ROOT / "config" / "scenarios" / "calibration_sweep.yaml"
#: the working range the comparison covers: surface distance d (mm) and incidence theta (rad)
D_MM = np.linspace(15.0, 110.0, 20)
THETA = np.radians(np.linspace(-60.0, 60.0, 13))


def _response(beta: tuple[float, ...]) -> np.ndarray:
    d, th = np.meshgrid(D_MM, THETA)
    return sensor_response(d, th, 1.0, *beta)


def _worst_relative(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    ha, hb = _response(a), _response(b)
    return float(np.max(np.abs(ha / hb - 1.0)))


@pytest.fixture(scope="module")
def fitted() -> tuple[World, tuple[tuple[float, float, float, float], ...]]:
    """A 3 mm version of the shipped sweep (u -45..45 mm, w 34..250 mm), 3 samples a point,
    every sensor, fitted as ``psn-daemon calibrate`` does (default options)."""
    world = World(load_scenario(SWEEP))
    u, w = np.meshgrid(np.arange(-45.0, 46.0, 3.0), np.arange(34.0, 251.0, 3.0))
    u, w = np.repeat(u.ravel(), 3), np.repeat(w.ravel(), 3)
    rng = np.random.default_rng(7)
    sig = [world.sensor_sample(n, u, w, rng) for n in world.sensor_names]
    sweep = sweep_from_arrays(world.sensor_names, [u] * 4, [w] * 4, sig,
                              saturation_mv=world.truth.params.adc_full_scale_mv)
    res = fit_sweep(sweep, PSN4.object.radius)
    return world, tuple(f.beta for f in res.fits)


def test_the_sweep_simulates_heads_other_than_psn4s_betas(fitted) -> None:
    world, _ = fitted
    heads = world.truth.beta
    for i, s in enumerate(PSN4.sensors):
        assert _worst_relative(tuple(heads[i]), s.beta) > 0.05, s.name


def test_psn4s_betas_are_the_fit_of_the_simulated_heads(fitted) -> None:
    world, betas = fitted
    for s, b in zip(PSN4.sensors, betas, strict=True):
        assert _worst_relative(b, s.beta) < 0.01, (s.name, b, s.beta)
        # psn4's model against the heads' true response on the axis (u = 0, theta = 0): the
        # fit follows the Fig. 2-like truth over the working range to a few per cent
        w = D_MM + PSN4.object.radius
        true = world.sensor_response(s.name, np.zeros_like(w), w)
        fit = sensor_response(D_MM, np.zeros_like(D_MM), 1.0, *s.beta)
        assert np.max(np.abs(fit / true - 1.0)) < 0.06, s.name
