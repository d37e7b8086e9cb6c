"""The fast EKF (scalar and numpy paths) computes the same filter as the reference Ekf.

Long random runs with varying tau, dropped frames, gaps beyond max_gap_s, missing and garbage
samples, sensors out of model and gating: every step's state, covariance, NIS, S and masks
agree to 1e-9 (relative to each quantity's scale), and so do the counters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from psn_daemon.estimation.ekf import Ekf, StepResult
from psn_daemon.estimation.fast_ekf import (
    GATED,
    MISSING,
    OUT_OF_MODEL,
    SCALAR_MAX_M,
    USED,
    FastEkf,
    StepOut,
    make_ekf,
)
from psn_daemon.model.layouts import fan_config, signals_for, trajectory

TOL = 1e-9


def _close(a: np.ndarray | float, b: np.ndarray | float) -> bool:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return False
    if not np.array_equal(np.isnan(a), np.isnan(b)):
        return False
    a, b = np.nan_to_num(a), np.nan_to_num(b)
    scale = max(1.0, float(np.abs(b).max(initial=0.0)))
    return bool(np.abs(a - b).max(initial=0.0) <= TOL * scale)


def _assert_same(r: StepResult, ref: StepResult, k: int) -> None:
    for name in ("used", "missing", "out_of_model", "gated"):
        assert np.array_equal(getattr(r, name), getattr(ref, name)), (k, name)
    assert (r.reinit, r.rejected, r.tau) == (ref.reinit, ref.rejected, ref.tau), k
    for name in ("x", "P", "x_prior", "P_prior", "S", "nis", "innovation", "h_pred"):
        assert _close(getattr(r, name), getattr(ref, name)), (k, name, getattr(r, name),
                                                               getattr(ref, name))


def _messy_run(m: int, n: int, seed: int, gate: float | None):
    """Config and a sample stream with every kind of trouble in it."""
    over = {"max_gap_s": 0.05}
    if gate is not None:
        over["gate_mahalanobis2"] = gate
    cfg = fan_config(m, seed=seed, filter_overrides=over)
    rng = np.random.default_rng(seed)
    t = (np.arange(n) + rng.uniform(0.0, 0.5, n)) * 1e-3      # jittered 1 kHz
    x_true = trajectory(t)
    # A sideways excursion to q1 = 70 mm and back: sensors leave the model's domain.
    bump = np.clip(1.0 - np.abs(np.arange(n) - n / 2) / (n / 3), 0.0, None)
    x_true[:, 0] += 70.0 * bump
    y = signals_for(cfg, x_true, rng=rng)
    # Dropped frames: remove 5 % of samples (longer predictions), and two long gaps (re-init).
    keep = rng.random(n) > 0.05
    t, y = t[keep], y[keep]
    t[len(t) // 3:] += 0.2
    t[2 * len(t) // 3:] += 0.07
    y[rng.random(y.shape) < 0.1] = np.nan                 # missing samples
    y[rng.random(y.shape) < 0.01] = np.inf                # garbage: treated as missing
    if gate is not None:
        y[rng.random(y.shape) < 0.01] *= 30.0             # outliers, for the gate to catch
    return cfg, t, y


@pytest.mark.parametrize(("m", "mode", "gate"), [
    (3, "scalar", None), (4, "scalar", None), (4, "scalar", 9.0), (7, "scalar", 16.0),
    (4, "vector", 9.0), (40, "vector", None), (40, "vector", 12.0), (40, "scalar", 12.0),
])
def test_fast_matches_reference_over_long_messy_run(m: int, mode: str, gate: float | None) -> None:
    cfg, t, y = _messy_run(m, 1500, seed=m + (0 if gate is None else 1), gate=gate)
    ref, fast = Ekf(cfg), FastEkf(cfg, mode=mode)  # type: ignore[arg-type]
    assert fast.mode == mode
    kinds = {"oom": 0, "gated": 0, "missing": 0, "reinit": 0}
    for k in range(len(t)):
        a = ref.step(float(t[k]), y[k])
        b = fast.step(float(t[k]), y[k])
        _assert_same(b, a, k)
        kinds["oom"] += int(a.out_of_model.any())
        kinds["gated"] += int(a.gated.any())
        kinds["missing"] += int(a.missing.any())
        kinds["reinit"] += int(a.reinit)
    for name in ("n_out_of_model", "n_gated", "n_steps", "n_rejected", "n_resets"):
        assert getattr(fast, name) == getattr(ref, name), name
    # The run really exercised every path it claims to.
    assert kinds["missing"] > 0 and kinds["reinit"] == 3 and ref.n_resets == 2
    assert kinds["oom"] > 0
    if gate is not None:
        assert kinds["gated"] > 0


@pytest.mark.parametrize("detail", [False, True])
@pytest.mark.parametrize("impl", ["scalar", "vector", "plain"])
def test_step_into_matches_step(impl: str, detail: bool) -> None:
    """``step_into`` gives ``step``'s numbers; with ``StepOut(m, detail=True)`` also its h_pred
    and innovation (bit for bit, NaN where ``step`` has NaN)."""
    cfg, t, y = _messy_run(4, 600, seed=3, gate=9.0)
    a, b = ((FastEkf(cfg, impl), FastEkf(cfg, impl)) if impl != "plain"  # type: ignore[arg-type]
            else (Ekf(cfg), Ekf(cfg)))
    out = StepOut(cfg_m := len(cfg.sensors), detail=detail)
    assert (out.h_pred is None) == (out.innovation is None) == (not detail)
    for k in range(len(t)):
        r = a.step(float(t[k]), y[k])
        o = b.step_into(float(t[k]), y[k], out)
        assert o is out
        assert np.array_equal(o.x, r.x) and np.array_equal(o.P, r.P)
        assert (math.isnan(o.nis) and math.isnan(r.nis)) or o.nis == r.nis
        assert np.array_equal(o.status == USED, r.used)
        assert np.array_equal(o.status == MISSING, r.missing)
        assert np.array_equal(o.status == OUT_OF_MODEL, r.out_of_model)
        assert np.array_equal(o.status == GATED, r.gated)
        assert (o.n_used, o.n_out_of_model, o.n_gated) == (
            r.n_used, int(r.out_of_model.sum()), int(r.gated.sum()))
        assert o.reinit == r.reinit and o.tau == r.tau
        if detail:
            assert np.array_equal(o.h_pred, r.h_pred, equal_nan=True), k
            assert np.array_equal(o.innovation, r.innovation, equal_nan=True), k
            assert np.isnan(o.innovation[o.status != USED]).all()
    assert out.status.shape == (cfg_m,)


def test_make_ekf_picks_implementation_by_flag_and_size() -> None:
    cfg4 = fan_config(4)
    assert isinstance(make_ekf(cfg4, fast=False), Ekf)
    f = make_ekf(cfg4)
    assert isinstance(f, FastEkf) and f.mode == "scalar"
    big = make_ekf(fan_config(SCALAR_MAX_M + 1))
    assert isinstance(big, FastEkf) and big.mode == "vector"


def test_reset_and_initial_state_interface() -> None:
    cfg = fan_config(4)
    for f in (Ekf(cfg), FastEkf(cfg)):
        assert np.array_equal(f.x, np.array(cfg.filter.x0))
        assert np.array_equal(f.P, np.diag(cfg.filter.p0))
        f.step(0.0, np.full(4, 100.0))
        f.step(0.001, np.full(4, 100.0))
        assert f.n_steps == 2 and not np.array_equal(f.x, np.array(cfg.filter.x0))
        f.reset(x0=np.array([1.0, 2.0, 90.0, 0.0, 1.0]), P0=np.eye(5))
        assert np.array_equal(f.x, [1.0, 2.0, 90.0, 0.0, 1.0]) and np.array_equal(f.P, np.eye(5))
        assert f.step(5.0, np.full(4, 100.0)).reinit      # no prediction across a reset
        assert f.n_steps == 3                              # counters survive a reset


@pytest.mark.parametrize("fast", [False, True])
def test_wrong_signal_count_and_bad_time_are_refused(fast: bool) -> None:
    f = make_ekf(fan_config(4), fast=fast)
    with pytest.raises(ValueError, match="expected 4 signals"):
        f.step(0.0, np.zeros(3))
    f.step(1.0, np.zeros(4))
    with pytest.raises(ValueError, match="backwards"):
        f.step(0.5, np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        f.step(math.nan, np.zeros(4))
