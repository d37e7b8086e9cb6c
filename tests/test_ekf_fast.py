"""The fast EKF (scalar and numpy paths) computes the same filter as the reference Ekf.

Each comparison is of one step from the same prior: before every step the fast filter is set
to the reference's posterior (and time), so both start from identical numbers and rounding
cannot compound. A free-running comparison cannot hold a fixed tolerance on every machine:
the filters round differently (operation order, numpy's SIMD kernels), and over a long run with
ill-conditioned stretches each step starts from the other's rounded posterior.

One step's outputs are compared with tolerances from a first-order rounding model of that step
(:func:`_assert_same`): masks, counters and decisions exactly; the numbers within ``C_ROUND``
units of rounding of the scale each quantity is computed at, amplified by that step's own
condition where it solves with S. The inputs are long messy runs (varying tau, dropped frames,
gaps beyond max_gap_s, missing and garbage samples, sensors out of model, gating) and many
random priors.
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
from psn_daemon.model.measurement import SensorArray, measure

EPS = float(np.finfo(float).eps)
#: Units of rounding allowed on each quantity's scale below. The largest seen on the runs of
#: this file is ~30 (the NIS, a sum over the used sensors of products of solved terms); 2**10
#: leaves room for numpy's SIMD kernels (transcendentals within 4 ulp rather than 1) and
#: summation orders of other CPUs, and is still ~1e-13 of each scale.
C_ROUND = 2.0**10


def _within(a: np.ndarray | float, b: np.ndarray | float, scale: np.ndarray | float,
            tol: float) -> bool:
    """``|a - b| <= tol * scale`` elementwise; NaN where ``b`` is NaN and nowhere else."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
        return False
    ok = ~np.isnan(b)
    return bool((np.abs(a - b)[ok] <= (tol * np.broadcast_to(scale, b.shape))[ok]).all())


def update_amplification(H: np.ndarray, P: np.ndarray, S: np.ndarray, r: np.ndarray) -> float:
    """How much one update with ``H`` (k, 5), prior ``P``, ``S = H P H^T + R`` and R's diagonal
    ``r`` amplifies a rounding of S: ``rho * snr`` (>= 1).

    S is formed to about ``eps`` times ``|H| |P| |H|^T + R`` (componentwise); where P's
    correlations cancel in H P H^T, that is ``rho`` times S's own size. The solve with S and
    the Joseph form's ``I - K H`` (entries as small as R/S along a well-observed direction)
    amplify that relative error by at most the update's largest signal-to-noise ratio
    ``snr = lambda_max(R^-1/2 S R^-1/2)``, which also bounds S's condition number (R's
    diagonal is equal here).
    """
    Ha = np.abs(H)
    s_abs = Ha @ np.abs(P) @ Ha.T + np.diag(r)
    sd = np.sqrt(np.diag(S))
    rho = float(np.max(s_abs / np.outer(sd, sd)))
    w = 1.0 / np.sqrt(r)
    snr = float(np.linalg.eigvalsh(w[:, None] * S * w[None, :]).max())
    return max(1.0, rho) * max(1.0, snr)


def step_tolerance(ref: StepResult, arr: SensorArray, r_diag: np.ndarray) -> float:
    """:func:`update_amplification` of ``ref``'s update (1 when no sensor was used)."""
    idx = np.flatnonzero(ref.used)
    if not idx.size:
        return 1.0
    return update_amplification(measure(ref.x_prior, arr).H[idx], ref.P_prior, ref.S, r_diag[idx])


def _assert_same(r: StepResult, ref: StepResult, arr: SensorArray, r_diag: np.ndarray, y: np.ndarray,
                 k: int) -> float:
    """``r`` is the same step as ``ref``, computed from the same prior, up to rounding (masks,
    decisions and the update's number of linearisations exactly).

    Scales (first-order rounding of each computation; sigma = sqrt(diag P_prior)):
    - x_prior, P_prior (Phi x, Phi P Phi^T + Q of the same posterior): ``|x| + sigma`` and
      ``sigma_i sigma_j``;
    - h_pred (eq. (4) at the same prior): ``|h_i| + sum_j |H_ij| L_j``, L the lengths that
      enter eq. (2): ``|q| + |sensor position| + r`` for q1, q2 and ``|lambda|`` for lambda;
    - innovation: that plus ``|y_i|``;
    - S: ``|H| |P| |H|^T + R``;
    - x, P, NIS after the update: ``|x| + sigma``, ``sigma_i sigma_j`` and ``NIS + k`` (k the
      used sensors), times :func:`step_tolerance`.
    Returns the tolerance used on the update's outputs, relative to their scale.
    """
    for name in ("used", "missing", "out_of_model", "gated"):
        assert np.array_equal(getattr(r, name), getattr(ref, name)), (k, name)
    assert (r.reinit, r.rejected, r.tau) == (ref.reinit, ref.rejected, ref.tau), k
    assert r.iterations == ref.iterations, k
    sig = np.sqrt(np.diag(ref.P_prior))
    tol = C_ROUND * EPS
    mm = measure(ref.x_prior, arr)
    g = float(np.max(np.hypot(arr.sx, arr.sy))) + arr.radius
    q = np.abs(ref.x_prior)
    lengths = np.array([q[0] + g, 0.0, q[2] + g, 0.0, q[4]])
    h_scale = np.abs(mm.h) + np.abs(mm.H) @ lengths
    idx = np.flatnonzero(ref.used)
    H = np.abs(mm.H[idx])
    amp = step_tolerance(ref, arr, r_diag)
    checks = {
        "x_prior": (np.abs(ref.x_prior) + sig, tol),
        "P_prior": (np.outer(sig, sig), tol),
        "h_pred": (h_scale, tol),
        "innovation": (h_scale + np.abs(np.nan_to_num(y, posinf=0.0, neginf=0.0)), tol),
        "S": (H @ np.abs(ref.P_prior) @ H.T + np.diag(r_diag[idx]), tol),
        "x": (np.abs(ref.x) + sig, tol * amp),
        "P": (np.outer(sig, sig), tol * amp),
        "nis": (abs(ref.nis) + idx.size if idx.size else 1.0, tol * amp),
    }
    for name, (scale, t) in checks.items():
        a, b = getattr(r, name), getattr(ref, name)
        assert _within(a, b, scale, t), (k, name, a, b, np.abs(np.asarray(a) - b) / scale / EPS)
    return tol * amp


def _assert_same_from_same_priors(ref: Ekf, fast: FastEkf | Ekf, t: np.ndarray,
                                  y: np.ndarray) -> list[tuple[StepResult, float]]:
    """Run ``ref`` over ``(t, y)``; before each step set ``fast`` to ref's posterior and time,
    step both and compare the step (:func:`_assert_same`). Returns ref's results with each
    step's update tolerance."""
    arr = SensorArray.from_config(ref.cfg)
    r_diag = ref.cfg.r_diag()
    out = []
    for k in range(len(t)):
        if k:
            fast.reset(x0=ref.x, P0=ref.P)
            fast.t = ref.t
        a = ref.step(float(t[k]), y[k])
        b = fast.step(float(t[k]), y[k])
        out.append((a, _assert_same(b, a, arr, r_diag, y[k], k)))
    return out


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
def test_fast_matches_reference_step_by_step_over_long_messy_run(
        m: int, mode: str, gate: float | None) -> None:
    cfg, t, y = _messy_run(m, 1500, seed=m + (0 if gate is None else 1), gate=gate)
    ref, fast = Ekf(cfg), FastEkf(cfg, mode=mode)  # type: ignore[arg-type]
    assert fast.mode == mode
    steps = _assert_same_from_same_priors(ref, fast, t, y)
    for name in ("n_out_of_model", "n_gated", "n_steps", "n_rejected", "n_resets"):
        assert getattr(fast, name) == getattr(ref, name), name
    # The run really exercised every path it claims to.
    res = [a for a, _ in steps]
    assert sum(a.missing.any() for a in res) > 0 and sum(a.reinit for a in res) == 3
    assert ref.n_resets == 2 and sum(a.out_of_model.any() for a in res) > 0
    if gate is not None:
        assert sum(a.gated.any() for a in res) > 0
    # Most updates are compared far tighter than 1e-9: the tolerance is loose only in the
    # few ill-conditioned steps.
    tols = np.array([tol for a, tol in steps if a.n_used])
    assert np.median(tols) < 1e-11 and np.mean(tols < 1e-9) > 0.9


def _random_prior(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A state in front of the fan or beside it (|q1| up to 60 mm) and a covariance with random
    scales (position 0.05-20 mm, velocity 1-300 mm/s, lambda 1e-3-0.3) and random, up to
    nearly singular, correlations."""
    x = np.array([rng.uniform(-60.0, 60.0), rng.normal(0.0, 100.0), rng.uniform(45.0, 110.0),
                  rng.normal(0.0, 100.0), rng.uniform(0.4, 1.5)])
    lo, hi = np.log([0.05, 1.0, 0.05, 1.0, 1e-3]), np.log([20.0, 300.0, 20.0, 300.0, 0.3])
    sig = np.exp(rng.uniform(lo, hi))
    A = rng.standard_normal((5, int(rng.integers(1, 6))))
    C = A @ A.T + 10.0 ** rng.uniform(-6.0, 0.0) * np.eye(5)
    d = 1.0 / np.sqrt(np.diag(C))
    return x, (C * np.outer(d, d)) * np.outer(sig, sig)


@pytest.mark.parametrize(("m", "mode", "gate"), [
    (3, "scalar", None), (4, "scalar", 9.0), (4, "vector", 9.0), (7, "scalar", None),
    (40, "vector", 12.0), (40, "scalar", None),
])
def test_fast_matches_reference_one_step_from_random_priors(
        m: int, mode: str, gate: float | None) -> None:
    """One step (a prediction of 0-4 ms, then the update) from each of 300 random priors, with
    signals of a state drawn from that prior, missing samples, garbage and outliers."""
    over: dict[str, object] = {} if gate is None else {"gate_mahalanobis2": gate}
    cfg = fan_config(m, seed=m, filter_overrides=over)
    arr = SensorArray.from_config(cfg)
    r_diag = cfg.r_diag()
    rng = np.random.default_rng(100 + m)
    ref, fast = Ekf(cfg), FastEkf(cfg, mode=mode)  # type: ignore[arg-type]
    seen = {"used": 0, "out_of_model": 0, "gated": 0, "missing": 0}
    for k in range(300):
        x, P = _random_prior(rng)
        truth = x + np.linalg.cholesky(P + 1e-12 * np.eye(5)) @ rng.standard_normal(5)
        y = signals_for(cfg, truth[None, :], rng=rng)[0]
        y[rng.random(m) < 0.1] = np.nan
        y[rng.random(m) < 0.02] = np.inf
        y[rng.random(m) < 0.05] *= 30.0
        tau = float(rng.choice([0.0, rng.uniform(0.0, 4e-3)]))
        for f in (ref, fast):
            f.reset(x0=x, P0=P)
            f.t = 1.0
        a = ref.step(1.0 + tau, y)
        b = fast.step(1.0 + tau, y)
        _assert_same(b, a, arr, r_diag, y, k)
        for name in seen:
            seen[name] += int(getattr(a, name).any())
    for name in ("n_out_of_model", "n_gated", "n_steps", "n_rejected"):
        assert getattr(fast, name) == getattr(ref, name), name
    assert seen["used"] > 200 and seen["out_of_model"] > 0 and seen["missing"] > 0
    if gate is not None:
        assert seen["gated"] > 0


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
