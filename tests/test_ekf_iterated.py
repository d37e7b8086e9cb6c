"""The iterated update (IEKF, Bell & Cathey 1993; ``filter.update``) in all three EKF paths.

- ``iterations: 1`` (the default) is the paper's eq. (5) bit for bit.
- The fast paths (scalar and vector) agree with the reference :class:`Ekf` step by step from
  the same priors (to one step's rounding, see test_ekf_fast), over long messy runs and the
  paper's experiments, iteration counts and counters included.
- From an honest P0 20-25 mm off, the plain EKF's first step leaves the model's domain; the
  iterated one stays inside and lands near the truth, without raising the MAP cost.
- At convergence the iterate is a stationary point of the MAP cost to within what the stopping
  rule guarantees, and P is the Joseph form at the final iterate.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from test_ekf_fast import (
    C_ROUND,
    EPS,
    _assert_same,
    _assert_same_from_same_priors,
    _messy_run,
    update_amplification,
)

from psn_daemon.config import load_config
from psn_daemon.config.loader import loads_config
from psn_daemon.config.types import DEFAULT_ITERATE_ABOVE_MM
from psn_daemon.errors import ConfigError
from psn_daemon.estimation.ekf import Ekf
from psn_daemon.estimation.fast_ekf import FastEkf, StepOut
from psn_daemon.estimation.iekf import iterated_update
from psn_daemon.model.layouts import fan_config, signals_for
from psn_daemon.model.measurement import SensorArray, measure

ROOT = Path(__file__).resolve().parent.parent
PSN4 = load_config(ROOT / "config" / "psn4.yaml")
TRUTH = np.array([5.0, 0.0, 70.0, 0.0, 1.0])
X0_FAR = np.array([-16.0, 0.0, 95.0, 0.0, 0.6])           # Sec. 4.1's start: 21 and 25 mm off


def _cfg(iterations: int, **over: object):  # type: ignore[no-untyped-def]
    import dataclasses
    f = dataclasses.replace(PSN4.filter, update_iterations=iterations, **over)
    return dataclasses.replace(PSN4, filter=f)


def _map_cost(x: np.ndarray, xp: np.ndarray, Pp: np.ndarray, y: np.ndarray,
              arr: SensorArray) -> float:
    mm = measure(x, arr)
    assert mm.valid.all()
    e = y - mm.h
    d = x - xp
    return float(d @ np.linalg.solve(Pp, d) + e @ e)     # R = I mV²


def test_one_iteration_is_the_plain_ekf_bit_for_bit() -> None:
    cfg, t, y = _messy_run(4, 800, seed=5, gate=9.0)
    assert cfg.filter.update_iterations == 1                 # the default
    import dataclasses
    cfg1 = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, update_iterations=1,
                                                               update_tol_mm=0.5))
    for a, b in ((Ekf(cfg), Ekf(cfg1)), (FastEkf(cfg, "scalar"), FastEkf(cfg1, "scalar")),
                 (FastEkf(cfg, "vector"), FastEkf(cfg1, "vector"))):
        for k in range(len(t)):
            ra, rb = a.step(float(t[k]), y[k]), b.step(float(t[k]), y[k])
            assert np.array_equal(ra.x, rb.x) and np.array_equal(ra.P, rb.P)
            assert rb.iterations == (1 if rb.n_used else 0)


@pytest.mark.parametrize(("m", "mode", "gate"), [
    (4, "scalar", None), (4, "scalar", 9.0), (7, "scalar", 16.0), (4, "vector", 9.0),
    (40, "vector", None), (40, "scalar", 12.0),
])
def test_fast_iterated_matches_reference_step_by_step_over_messy_run(
        m: int, mode: str, gate: float | None) -> None:
    """Every kind of trouble (missing, inf, gaps, gating, out of model, lambda driven towards
    0 by the excursion). The fast filter is re-synced to the reference's posterior after each
    step, so each step's update is compared from the same prior: in the degenerate stretches
    of this run (lambda ~ 1e-5, iterates at the domain's edge where dtheta/du -> inf) a
    free-running comparison amplifies rounding past 1e-9 (see the next test for free runs).
    Where the run drives lambda below 0.05 (the object pushed out of view, signals ~ 0 mV, the
    MAP explains them by lambda -> 0), H's position columns scale with lambda and one update's
    condition number with 1/lambda (1e7 at lambda 1e-7); there only the masks, iteration
    counts and finiteness are compared."""
    seed = m + 7 + (0 if gate is None else 1)
    over: dict[str, object] = {"max_gap_s": 0.05, "update": {"iterations": 5, "tol_mm": 1e-4}}
    if gate is not None:
        over["gate_mahalanobis2"] = gate
    _, t, y = _messy_run(m, 1200, seed=seed, gate=gate)
    cfg = fan_config(m, seed=seed, filter_overrides=over)
    assert cfg.filter.update_iterations == 5
    ref, fast = Ekf(cfg), FastEkf(cfg, mode=mode)  # type: ignore[arg-type]
    arr, r_diag = SensorArray.from_config(cfg), cfg.r_diag()
    hist = np.zeros(6, dtype=int)
    out = StepOut(m)
    twin = FastEkf(cfg, mode=mode)  # type: ignore[arg-type]
    n_compared = 0
    for k in range(len(t)):
        a = ref.step(float(t[k]), y[k])
        b = fast.step(float(t[k]), y[k])
        if min(a.x_prior[4], a.x[4]) > 0.05:
            _assert_same(b, a, arr, r_diag, y[k], k)
            n_compared += 1
        else:
            for name in ("used", "missing", "out_of_model", "gated"):
                assert np.array_equal(getattr(b, name), getattr(a, name)), (k, name)
            assert np.isfinite(b.x).all() and np.isfinite(b.P).all()
        assert b.iterations == a.iterations, k
        o = twin.step_into(float(t[k]), y[k], out)
        assert np.array_equal(o.x, b.x) and np.array_equal(o.P, b.P)
        assert o.iterations == b.iterations
        hist[a.iterations] += 1
        for f in (fast, twin):
            f.reset(x0=a.x, P0=a.P)
            f.t = ref.t
    for name in ("n_out_of_model", "n_gated", "n_rejected"):
        assert getattr(fast, name) == getattr(ref, name), name
    assert hist[0] > 0 and hist[2:].sum() > 0             # no-update steps and real iterations
    assert ref.n_out_of_model > 0 and ref.n_resets == 2
    assert n_compared > 0.6 * len(t), n_compared


@pytest.mark.parametrize("mode", ["scalar", "vector"])
@pytest.mark.parametrize("key", ["4.1", "4.2", "4.3"])
def test_fast_iterated_matches_reference_step_by_step_on_the_paper_experiments(
        key: str, mode: str) -> None:
    """psn4's default (iterated) filter over 1.5 s of each paper experiment, from its far
    start (the big first iterated updates, then the steady state), each step from the
    reference's posterior: x, P, NIS, S and iteration counts as in test_ekf_fast."""
    from psn_daemon.experiments.paper import EXPERIMENTS, SCENARIO_DIR
    from psn_daemon.sim import World, load_scenario

    ex = EXPERIMENTS[key]
    sc = load_scenario(SCENARIO_DIR / ex.scenario)
    w = World(sc, PSN4)
    t = np.arange(1500) * 1e-3
    y = w.sample(t[:, None], np.random.default_rng(sc.seed))
    ref, fast = Ekf(PSN4), FastEkf(PSN4, mode=mode)  # type: ignore[arg-type]
    for f in (ref, fast):
        f.reset(x0=np.array(ex.x0))
    iters = np.array([a.iterations for a, _ in _assert_same_from_same_priors(ref, fast, t, y)])
    # It really iterated the acquisition's big steps; the steady state's plain steps (tens of
    # µm, below iterate_above_mm) are the plain EKF's.
    assert iters[0] >= 2
    assert (iters[500:] == 1).all()


@pytest.mark.parametrize("mode", ["plain", "scalar", "vector"])
def test_small_plain_steps_are_the_plain_ekf_bit_for_bit(mode: str) -> None:
    """With iterations 5, every update whose plain step moves (q1, q2) by less than
    iterate_above_mm is the plain EKF's from the same prior, bit for bit (x, P, NIS, one
    linearisation); larger ones are iterated. Over a far start and then tracking."""
    from psn_daemon.experiments.paper import EXPERIMENTS, SCENARIO_DIR
    from psn_daemon.sim import World, load_scenario

    ex = EXPERIMENTS["4.3"]
    sc = load_scenario(SCENARIO_DIR / ex.scenario)
    t = np.arange(800) * 1e-3
    y = World(sc, PSN4).sample(t[:, None], np.random.default_rng(sc.seed))
    thr = PSN4.filter.update_iterate_above_mm
    assert PSN4.filter.update_iterations == 5 and thr > 0.0

    def make(cfg):  # type: ignore[no-untyped-def]
        return Ekf(cfg) if mode == "plain" else FastEkf(cfg, mode=mode)  # type: ignore[arg-type]
    it, plain = make(PSN4), make(_cfg(1))
    it.reset(x0=np.array(ex.x0))
    n_plain = n_iter = 0
    for k in range(t.size):
        a = it.step(float(t[k]), y[k])
        plain.reset(x0=a.x_prior, P0=a.P_prior)
        plain.t = None if k == 0 else float(t[k])
        b = plain.step(float(t[k]), y[k])
        assert np.array_equal(b.x_prior, a.x_prior) and np.array_equal(b.P_prior, a.P_prior)
        step = math.hypot(b.x[0] - a.x_prior[0], b.x[2] - a.x_prior[2])
        if step < thr:
            assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P), k
            assert a.nis == b.nis and a.iterations == 1, k
            n_plain += 1
        else:
            assert a.iterations >= 2, k
            n_iter += 1
    assert n_iter >= 1 and n_plain > 0.95 * t.size


def test_iterated_update_always_takes_the_first_step() -> None:
    """A plain step far below tol_mm still moves x exactly as the plain EKF (eq. (5)) does,
    and P is its Joseph form (the bug was: x stayed at the prior while P was updated)."""
    arr = SensorArray.from_config(PSN4)
    rng = np.random.default_rng(7)
    xp = TRUTH.copy()
    Pp = np.diag([0.01, 1.0, 0.01, 1.0, 1e-4])
    y = measure(TRUTH, arr).h + 0.01 * rng.standard_normal(4)
    m0 = measure(xp, arr)
    r = np.ones(4)

    def meas(x: np.ndarray):  # type: ignore[no-untyped-def]
        mm = measure(x, arr)
        return (mm.h, mm.H) if mm.valid.all() else None

    S = m0.H @ Pp @ m0.H.T + np.diag(r)
    K = Pp @ m0.H.T @ np.linalg.inv(S)
    x_plain = xp + K @ (y - m0.h)
    step = math.hypot(*(x_plain - xp)[[0, 2]])
    assert 0.0 < step < 1e-3
    x, P, _, n = iterated_update(xp, Pp, y, r, m0.h, m0.H, meas, 5, 1.0)   # tol 1 mm >> step
    # The first step taken; the second linearisation (at it) finds the next step sub-tolerance.
    assert n == 2 and not np.array_equal(x, xp)
    np.testing.assert_allclose(x, x_plain, rtol=1e-12, atol=1e-15)
    # P: the Joseph form with the gain at that last linearisation point (x itself).
    H1 = measure(x, arr).H
    K1 = Pp @ H1.T @ np.linalg.inv(H1 @ Pp @ H1.T + np.diag(r))
    A = np.eye(5) - K1 @ H1
    np.testing.assert_allclose(P, A @ Pp @ A.T + K1 @ K1.T, rtol=1e-9, atol=1e-15)


def test_first_update_from_20_mm_off_stays_in_the_domain() -> None:
    arr = SensorArray.from_config(PSN4)
    y = measure(TRUTH, arr).h
    plain, it = Ekf(_cfg(1)), Ekf(_cfg(5))
    for f in (plain, it):
        f.reset(x0=X0_FAR)
    assert np.diag(plain.P)[[0, 2]].tolist() == [400.0, 400.0]
    rp = plain.step(0.0, y)
    # The paper's single step overshoots out of the model's domain: lost from then on.
    assert not measure(rp.x, arr).valid.any()
    assert plain.step(0.001, y).n_used == 0
    ri = it.step(0.0, y)
    assert ri.n_used == 4 and 2 <= ri.iterations <= 5
    assert math.hypot(ri.x[0] - TRUTH[0], ri.x[2] - TRUTH[2]) < 1.0
    assert abs(ri.x[4] - 1.0) < 0.05
    assert _map_cost(ri.x, X0_FAR, ri.P_prior, y, arr) < _map_cost(X0_FAR, X0_FAR, ri.P_prior, y, arr)
    assert measure(ri.x, arr).valid.all() and it.step(0.001, y).n_used == 4


def test_converged_iterate_is_the_map_point_and_P_is_joseph_there() -> None:
    """The bound is what the stopping rule guarantees. With ``g = P_p^-1 (x - x_p) - H^T R^-1
    (y - h)`` (half the gradient of the MAP cost J at the returned x) and the Gauss–Newton
    information ``L = P_p^-1 + H^T R^-1 H`` there, the Gauss–Newton step from x (Bell &
    Cathey's, in the information form by the matrix inversion lemma) is ``dx = -L^-1 g``. The
    iteration returns x once that step moves (q1, q2) by less than ``tol_mm``, so at x
    ``hypot((L^-1 g)[0], (L^-1 g)[2]) < tol_mm``; evaluating g adds rounding of about eps
    times its terms' sizes ``T = |P_p^-1 (x - x_p)| + |H^T R^-1 (y - h)|``, i.e. up to
    ``C_ROUND * eps * |L^-1| T`` on the step. tol_mm is 1e-6 mm, where a step changes J by
    ~|H|^2 tol² ≈ 1e-10, far above J's rounding (~1e-14), so the iteration stops by this
    rule and not by rounding in its descent test."""
    arr = SensorArray.from_config(PSN4)
    rng = np.random.default_rng(1)
    y = measure(TRUTH, arr).h + rng.standard_normal(4)
    xp = np.array([2.0, 0.0, 76.0, 0.0, 0.9])
    Pp = np.diag([400.0, 400.0, 400.0, 400.0, 0.25])
    m0 = measure(xp, arr)
    r = np.ones(4)
    tol_mm = 1e-6

    def meas(x: np.ndarray):  # type: ignore[no-untyped-def]
        mm = measure(x, arr)
        return (mm.h, mm.H) if mm.valid.all() else None

    x, P, nis, n = iterated_update(xp, Pp, y, r, m0.h, m0.H, meas, 50, tol_mm)
    assert 2 < n < 50                                     # it iterated, and stopped by itself
    mx = measure(x, arr)
    H = mx.H
    Pinv = np.linalg.inv(Pp)
    prior_term = Pinv @ (x - xp)
    meas_term = H.T @ ((y - mx.h) / r)
    g = prior_term - meas_term
    L = Pinv + H.T @ (H / r[:, None])
    Linv = np.linalg.inv(L)
    step = Linv @ g
    rounding = C_ROUND * EPS * (np.abs(Linv) @ (np.abs(prior_term) + np.abs(meas_term)))
    assert math.hypot(step[0], step[2]) < tol_mm + math.hypot(rounding[0], rounding[2])
    # Not a loose bound: from the prior, the same g is ~1e6 times larger.
    g0 = -m0.H.T @ ((y - m0.h) / r)
    assert math.hypot(*(np.linalg.inv(Pinv + m0.H.T @ m0.H) @ g0)[[0, 2]]) > 1.0
    # P: the Joseph form with the gain at x, to one update's rounding (test_ekf_fast).
    S = H @ Pp @ H.T + np.diag(r)
    K = Pp @ H.T @ np.linalg.inv(S)
    A = np.eye(5) - K @ H
    sig = np.sqrt(np.diag(Pp))
    amp = update_amplification(H, Pp, S, r)
    assert (np.abs(P - (A @ Pp @ A.T + K @ K.T)) <= C_ROUND * EPS * amp * np.outer(sig, sig)).all()
    S0 = m0.H @ Pp @ m0.H.T + np.eye(4)
    nu0 = y - m0.h
    amp0 = update_amplification(m0.H, Pp, S0, r)
    assert nis == pytest.approx(float(nu0 @ np.linalg.solve(S0, nu0)), rel=C_ROUND * EPS * amp0)


def test_cost_never_increases_and_iterations_are_bounded() -> None:
    """Over a noisy approach from far off, each iterated update lowers the MAP cost of its own
    prior and measurements, within ``iterations`` linearisations."""
    cfg = _cfg(4, update_tol_mm=1e-6)
    arr = SensorArray.from_config(cfg)
    f = Ekf(cfg)
    f.reset(x0=X0_FAR)
    rng = np.random.default_rng(3)
    t = np.arange(300) * 1e-3
    xs = np.tile(TRUTH, (t.size, 1))
    ys = signals_for(cfg, xs, rng=rng)
    for k in range(t.size):
        r = f.step(float(t[k]), ys[k])
        assert 1 <= r.iterations <= 4 and r.n_used == 4
        assert (_map_cost(r.x, r.x_prior, r.P_prior, ys[k], arr)
                <= _map_cost(r.x_prior, r.x_prior, r.P_prior, ys[k], arr))


@pytest.mark.parametrize("mode", ["plain", "scalar", "vector"])
def test_garbage_never_makes_nan_with_iterations(mode: str) -> None:
    cfg = _cfg(5)
    f = Ekf(cfg) if mode == "plain" else FastEkf(cfg, mode=mode)  # type: ignore[arg-type]
    arr = SensorArray.from_config(cfg)
    y = measure(TRUTH, arr).h
    for k, bad in enumerate((1e300, -1e300, 1e-300, 0.0, 5e3, 1e308, -5.0)):
        f.step(k * 1e-3, np.full(4, bad))
        f.step(k * 1e-3 + 5e-4, y)
        assert np.isfinite(f.x).all() and np.isfinite(f.P).all() and (np.diag(f.P) > 0).all()


_BASE = (ROOT / "config" / "psn4.yaml").read_text()
_UPDATE = "  update:\n    iterations: 5\n    tol_mm: 1.0e-3\n    iterate_above_mm: 0.5\n"


@pytest.mark.parametrize(("snippet", "key", "msg"), [
    ("  update: {iterations: 0}\n", "filter.update.iterations", "integer >= 1"),
    ("  update: {iterations: 2.5}\n", "filter.update.iterations", "expected an integer"),
    ("  update: {tol_mm: -1}\n", "filter.update.tol_mm", "> 0.0"),
    ("  update: {iterations: 3, tol: 1}\n", "filter.update.tol", "unknown key"),
    ("  update: 5\n", "filter.update", "expected a mapping"),
    ("  update: {iterate_above_mm: -0.1}\n", "filter.update.iterate_above_mm", ">= 0.0"),
    ("  update: {iterate_above_mm: big}\n", "filter.update.iterate_above_mm",
     "expected a number"),
    ("  reacquire_after: 200\n", "filter.reacquire_after", "supervisor.lost_after"),
])
def test_update_keys_are_validated(snippet: str, key: str, msg: str) -> None:
    assert _UPDATE in _BASE
    text = _BASE.replace(_UPDATE, "")
    text += snippet
    with pytest.raises(ConfigError) as ei:
        loads_config(text, base_dir=ROOT / "config")
    assert key in str(ei.value) and msg in str(ei.value)


def test_update_defaults() -> None:
    text = _BASE.replace(_UPDATE, "")
    f = loads_config(text, base_dir=ROOT / "config").filter
    assert (f.update_iterations, f.update_tol_mm) == (1, 1e-3)
    assert f.update_iterate_above_mm == DEFAULT_ITERATE_ABOVE_MM == 0.5
    assert (PSN4.filter.update_iterations, PSN4.filter.update_tol_mm) == (5, 1e-3)
