"""The simulated world: shapes, determinism, the truth model against eq. (1), trajectories."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psn_daemon.config import load_config
from psn_daemon.errors import ConfigError
from psn_daemon.model.geometry import sensor_frame
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.sim import World, load_scenario, loads_scenario
from psn_daemon.sim.trajectories import ConstantReflectance, Stationary

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "config" / "scenarios"
CFG = load_config(ROOT / "config" / "psn4.yaml")


def _world(traj: str, truth: str = "", refl: str = "", duration: float = 20.0) -> World:
    text = (f"spec: psn-scenario/1\nname: t\nduration_s: {duration}\nseed: 3\n"
            f"trajectory: {traj}\n" + (f"truth: {truth}\n" if truth else "")
            + (f"reflectance: {refl}\n" if refl else ""))
    return World(loads_scenario(text, source="t.yaml", base_dir=SCEN), CFG)


STAT = "{kind: stationary, q1: 3.0, q2: 75.0}"


def test_response_shapes_and_per_channel_times() -> None:
    w = World(load_scenario(SCEN / "paper_4_3_sinusoid.yaml"))
    m = w.m
    assert w.response(1.0).shape == (m,)
    t = np.array([1.0, 1.001, 1.002, 1.003])
    per = w.response(t)
    assert per.shape == (m,)
    for i in range(m):  # channel i sampled at its own multiplexed instant t[i]
        assert per[i] == pytest.approx(w.response(t[i])[i], rel=1e-12)
    series = w.response(np.linspace(0, 2, 7)[:, None])
    assert series.shape == (7, m)
    np.testing.assert_allclose(series[3], w.response(np.linspace(0, 2, 7)[3]))
    assert w.response(np.tile(t, (5, 1))).shape == (5, m)
    with pytest.raises(ValueError, match="broadcast against the 4 sensors"):
        w.response(np.zeros(7))


def test_sample_is_seeded_noisy_and_quantised() -> None:
    w = _world(STAT)
    t = np.arange(20000)[:, None] * 1e-3
    a = w.sample(t, w.rng())
    b = w.sample(t, w.rng())
    np.testing.assert_array_equal(a, b)
    c = w.sample(t, np.random.default_rng(99))
    assert not np.array_equal(a, c)
    lsb = w.scenario.truth.adc_lsb_mv
    np.testing.assert_allclose(a / lsb, np.round(a / lsb), atol=1e-9)
    err = a - w.response(t)
    assert abs(err.mean()) < 0.05
    # 1 mV rms noise plus the quantisation's lsb/sqrt(12)
    assert err.std() == pytest.approx(math.hypot(1.0, lsb / math.sqrt(12)), rel=0.03)


def test_noiseless_option() -> None:
    w = _world(STAT, truth="{noise_rms_mv: 0, adc_lsb_mv: 0}")
    np.testing.assert_array_equal(w.sample(0.5, w.rng()), w.response(0.5))


@settings(max_examples=60, deadline=None)
@given(q1=st.floats(-12, 12), q2=st.floats(40, 150), lam=st.floats(0.1, 2.0))
def test_eq1_truth_is_exactly_eq1(q1: float, q2: float, lam: float) -> None:
    """kind: eq1 reproduces the filter's h(x) of eqs. (1), (2), (4)."""
    base = _world(STAT, truth="{kind: eq1}").scenario
    w = World(replace(base, trajectory=Stationary(q1, q2), reflectance=ConstantReflectance(lam)), CFG)
    meas = measure(np.array([q1, 0.0, q2, 0.0, lam]), SensorArray.from_config(CFG))
    assert meas.valid.all()
    np.testing.assert_allclose(w.response(0.0), meas.h, rtol=1e-12)


def _relative_error_uw(u: np.ndarray, wr: np.ndarray) -> np.ndarray:
    fig2 = _world(STAT)
    eq1 = _world(STAT, truth="{kind: eq1}")
    return fig2.sensor_response(0, u, wr) / eq1.sensor_response(0, u, wr) - 1.0


def test_fig2_truth_has_the_papers_systematic_errors() -> None:
    """Small smooth bias in the calibrated region, large beyond 65 deg and below 10 mm (Fig. 2)."""
    r = CFG.object.radius
    th = np.radians(np.linspace(-55, 55, 23))
    d = np.linspace(15, 150, 28)
    T, D = np.meshgrid(th, d)
    U, W = r * np.sin(T), D + r * np.cos(T)
    central = _relative_error_uw(U, W)
    assert np.abs(central).max() < 0.08
    assert np.abs(central).max() > 0.005     # but it is not eq. (1)
    for deg in (68.0, 75.0, 80.0):
        e = _relative_error_uw(np.array([r * math.sin(math.radians(deg))]),
                               np.array([60 + r * math.cos(math.radians(deg))]))
        assert e[0] < -0.15, deg
    for dd in (3.0, 5.0, 7.0):
        e = _relative_error_uw(np.array([0.0]), np.array([dd + r]))
        assert e[0] < -0.2, dd


def test_truth_is_zero_off_the_cylinder_and_at_contact() -> None:
    w = _world(STAT)
    r = CFG.object.radius
    assert w.sensor_response("s1", r + 0.1, 80.0) == 0.0
    assert w.sensor_response("s1", 0.0, r) == 0.0          # d = 0: touching
    near_edge = w.sensor_response("s1", r - 1e-6, 80.0)
    assert 0.0 <= near_edge < 1e-3                        # continuous at the edge
    with pytest.raises(KeyError, match="no sensor 'x9'"):
        w.sensor_response("x9", 0.0, 80.0)


def test_sensor_frame_helper_agrees_with_response() -> None:
    w = _world(STAT)
    y = w.response(0.0)
    s = w.sensors
    u, wr = sensor_frame(3.0, 75.0, s.sx, s.sy, s.cos_a, s.sin_a)
    for i, name in enumerate(w.sensor_names):
        assert w.sensor_response(name, u[i], wr[i]) == pytest.approx(y[i], rel=1e-12)
        assert w.sensor_response(i, u[i], wr[i], lam=0.5) == pytest.approx(0.5 * y[i], rel=1e-12)


def test_truth_betas_override() -> None:
    b1, b2, b3, b4 = CFG.sensors[1].beta          # s2 at half the config's gain
    w = _world(STAT, truth=f"{{kind: eq1, betas: {{s2: [{b1 / 2!r}, {b2!r}, {b3!r}, {b4!r}]}}}}")
    w0 = _world(STAT, truth="{kind: eq1}")
    ratio = w.response(0.0) / w0.response(0.0)
    np.testing.assert_allclose(ratio, [1.0, 0.5, 1.0, 1.0], rtol=1e-12)
    with pytest.raises(ConfigError, match=r"t.yaml: truth.betas.s9: names no sensor"):
        _world(STAT, truth="{betas: {s9: [1.0, 2.0, 1.0, 5.0]}}")


@pytest.mark.parametrize("traj", [
    "{kind: sinusoid, start: [0, 140], end: [0, 50], amplitude: 8, frequency_hz: 0.5}",
    "{kind: sinusoid, start: [2, 100], axis: q2, amplitude: 5, frequency_hz: 1.5, phase_deg: 30}",
    "{kind: piecewise, interpolation: smooth, waypoints: [{t: 0, q1: 0, q2: 120}, "
    "{t: 4, q1: 10, q2: 90}, {t: 9, q1: -8, q2: 70}, {t: 12, q1: 0, q2: 55}]}",
    "{kind: piecewise, waypoints: [{t: 0, q1: 0, q2: 120}, {t: 4, q1: 10, q2: 90}]}",
])
def test_velocities_are_the_derivative_of_position(traj: str) -> None:
    w = _world(traj)
    t = np.linspace(0.013, 11.97, 400)
    h = 1e-5
    s, sp, sm = w.object_state(t), w.object_state(t + h), w.object_state(t - h)
    np.testing.assert_allclose(s.q1_dot, (sp.q1 - sm.q1) / (2 * h), atol=1e-3, rtol=1e-4)
    np.testing.assert_allclose(s.q2_dot, (sp.q2 - sm.q2) / (2 * h), atol=1e-3, rtol=1e-4)


def test_paper_4_3_trajectory() -> None:
    w = World(load_scenario(SCEN / "paper_4_3_sinusoid.yaml"))
    t = np.linspace(0, 20, 20001)
    s = w.object_state(t)
    assert s.q1.max() == pytest.approx(8.0, abs=1e-3) and s.q1.min() == pytest.approx(-8.0, abs=1e-3)
    assert s.q2[0] == 140.0 and s.q2[-1] == pytest.approx(50.0)
    assert np.all(np.diff(s.q2) <= 0)
    assert s.lam.min() >= 0.55 and s.lam.max() <= 1.0 and np.ptp(s.lam) > 0.3
    # held after the end
    assert w.object_state(25.0).q2_dot == 0.0


def test_step_reflectance() -> None:
    w = World(load_scenario(SCEN / "paper_4_2_black_white.yaml"))
    lam = w.object_state(np.array([0.0, 9.999, 10.0, 19.0])).lam
    np.testing.assert_array_equal(lam, [0.2, 0.2, 1.0, 1.0])
    ramp = _world(STAT, refl="{kind: step, before: 0.2, after: 1.0, t_s: 10, rise_s: 0.5}")
    lr = ramp.object_state(np.array([10.0, 10.25, 10.5])).lam
    np.testing.assert_allclose(lr, [0.2, 0.6, 1.0])
