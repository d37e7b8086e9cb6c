"""No NaN or inf ever reaches the EKF's state, whatever the signals or the object's position.

Decisions tested here (both implementations, identical behaviour):
- a non-finite signal (NaN, ±inf) is "no sample" (missing), never used;
- a sensor whose predicted geometry is outside eqs. (1)/(2) is skipped and counted;
- an update that would make x or P non-finite is rejected (prior kept, counted);
- a gap longer than max_gap_s re-initialises the filter instead of predicting across it;
- P stays symmetric and positive definite over 10^6 steps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psn_daemon.estimation.ekf import Ekf
from psn_daemon.estimation.fast_ekf import FastEkf, StepOut, make_ekf
from psn_daemon.model.layouts import fan_config, synthetic_signals

CFG4 = fan_config(4)


def _sane(f: Ekf | FastEkf) -> None:
    x, P = f.x, f.P
    assert np.isfinite(x).all() and np.isfinite(P).all()
    assert np.array_equal(P, P.T)
    assert (np.diag(P) > 0).all()


@pytest.fixture(params=["plain", "scalar", "vector"])
def ekf(request: pytest.FixtureRequest) -> Ekf | FastEkf:
    if request.param == "plain":
        return Ekf(CFG4)
    return FastEkf(CFG4, mode=request.param)


@pytest.mark.parametrize("where", [(0.0, 5000.0), (200.0, 80.0), (-200.0, 80.0), (0.0, -100.0),
                                   (1e200, 1e200)])
def test_object_far_away_or_beside_is_out_of_model_and_counted(ekf, where) -> None:
    q1, q2 = where
    ekf.reset(x0=np.array([q1, 0.0, q2, 0.0, 1.0]))
    for k in range(200):
        r = ekf.step(k * 1e-3, np.full(4, 50.0))
        assert r.out_of_model.all() and r.n_used == 0 and math.isnan(r.nis)
        assert np.isnan(r.h_pred).all()
    assert ekf.n_out_of_model == 800 and ekf.n_steps == 200
    _sane(ekf)
    assert ekf.P[0, 0] > 400.0        # no information: the prediction only widens P


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_signals_are_missing(ekf, bad) -> None:
    x0 = ekf.x
    for k in range(100):
        r = ekf.step(k * 1e-3, np.full(4, bad))
        assert r.missing.all() and not r.out_of_model.any() and r.n_used == 0
    assert ekf.n_out_of_model == 0
    _sane(ekf)
    assert ekf.x[2] == x0[2] and ekf.x[4] == x0[4]   # zero velocity, nothing observed


def test_garbage_huge_values_never_make_nan(ekf) -> None:
    t, y, _ = synthetic_signals(CFG4, 300, seed=3)
    y[50] = 1e300
    y[60] = [-1e308, 1e308, 5.0, 1e-300]
    y[70] = 1e150
    y[80:90] = 0.0
    for k in range(len(t)):
        ekf.step(float(t[k]), y[k])
        _sane(ekf)


def test_overflowing_model_is_out_of_model_in_both_paths() -> None:
    """A surface almost touching the sensor with a steep calibration: h = inf in eq. (1)
    (numpy) or OverflowError (Python's pow) — both paths call it out of model."""
    import dataclasses

    cfg = fan_config(1)
    s = dataclasses.replace(cfg.sensors[0], beta=(4.5e5, 200.0, 1.0, 5.0))
    cfg = dataclasses.replace(cfg, sensors=(s,))
    x0 = np.array([0.0, 0.0, cfg.object.radius - 5.0 + 1e-3, 0.0, 1.0])   # d + beta4 = 1 µm
    for f in (Ekf(cfg), FastEkf(cfg, mode="scalar"), FastEkf(cfg, mode="vector")):
        f.reset(x0=x0)
        r = f.step(0.0, np.array([100.0]))
        assert r.out_of_model.all() and f.n_out_of_model == 1
        _sane(f)


def test_overflowing_update_is_rejected_identically() -> None:
    results = []
    for f in (Ekf(CFG4), FastEkf(CFG4, mode="scalar"), FastEkf(CFG4, mode="vector")):
        f.step(0.0, np.full(4, 100.0))
        r = f.step(0.001, np.full(4, 1.7e308))
        assert r.rejected and r.n_used == 0 and math.isnan(r.nis) and f.n_rejected == 1
        assert np.array_equal(r.x, r.x_prior) and np.array_equal(r.P, r.P_prior)
        _sane(f)
        results.append(r.x)
    assert np.allclose(results[0], results[1], rtol=1e-12)
    assert np.allclose(results[0], results[2], rtol=1e-12)


def test_gate_rejects_garbage_instead_of_jumping() -> None:
    cfg = fan_config(4, filter_overrides={"gate_mahalanobis2": 16.0})
    t, y, _ = synthetic_signals(cfg, 400, seed=5)
    for fast in (False, True):
        f = make_ekf(cfg, fast=fast)
        for k in range(300):
            f.step(float(t[k]), y[k])
        x_before = f.x
        r = f.step(float(t[300]), np.array([1e12, y[300, 1], 1e12, y[300, 3]]))
        assert r.gated.tolist() == [True, False, True, False] and f.n_gated == 2
        assert abs(f.x[2] - x_before[2]) < 1.0


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=4,
                max_size=4), st.floats(min_value=1e-6, max_value=0.4))
@settings(max_examples=300, deadline=None)
def test_any_signals_keep_state_finite(ys: list[float], tau: float) -> None:
    for f in (Ekf(CFG4), FastEkf(CFG4)):
        f.step(0.0, np.full(4, 100.0))
        f.step(tau, np.array(ys))
        f.step(2 * tau, np.array(ys[::-1]))
        _sane(f)


def test_gap_beyond_max_gap_reinitialises(ekf) -> None:
    ekf.step(0.0, np.full(4, 100.0))
    ekf.step(0.001, np.full(4, 100.0))
    r = ekf.step(0.001 + CFG4.filter.max_gap_s * 1.01, np.full(4, 100.0))
    assert r.reinit and r.tau == 0.0 and ekf.n_resets == 1
    assert np.array_equal(r.x_prior, np.array(CFG4.filter.x0))
    r = ekf.step(0.002 + CFG4.filter.max_gap_s * 1.01, np.full(4, 100.0))
    assert not r.reinit and r.tau == pytest.approx(0.001)


def test_dropped_frame_is_a_longer_prediction() -> None:
    a, b = Ekf(CFG4), Ekf(CFG4)
    for f in (a, b):
        f.step(0.0, np.full(4, 100.0))
        f.x[1] = 10.0                   # 10 mm/s
    r = a.step(0.004, np.full(4, math.nan))          # three frames lost
    assert r.tau == pytest.approx(0.004) and r.x[0] == pytest.approx(b.x[0] + 0.04)


@pytest.mark.slow
def test_P_symmetric_positive_definite_after_a_million_steps() -> None:
    """10^6 steps of the fast path (the one the daemon runs) on noisy data with missing
    samples; the plain path is checked for 2*10^4 steps (it is ~10x slower)."""
    n, chunk = 1_000_000, 20_000
    t_c, y_c, _ = synthetic_signals(CFG4, chunk, seed=11)
    y_c[np.random.default_rng(0).random(y_c.shape) < 0.05] = np.nan
    f = FastEkf(CFG4)
    out = StepOut(4)
    min_eig = math.inf
    for c in range(n // chunk):
        t = t_c + c * chunk * 1e-3
        step = f.step_into
        for i in range(chunk):
            step(float(t[i]), y_c[i], out)
        assert np.array_equal(out.P, out.P.T)
        min_eig = min(min_eig, float(np.linalg.eigvalsh(out.P).min()))
    assert f.n_steps == n and f.n_rejected == 0 and f.n_resets == 0
    assert min_eig > 0.0 and np.isfinite(out.P).all()
    plain = Ekf(CFG4)
    for i in range(chunk):
        plain.step(float(t_c[i]), y_c[i])
    assert np.array_equal(plain.P, plain.P.T) and np.linalg.eigvalsh(plain.P).min() > 0.0
