"""The supervisory level: presence, acquisition from nothing, loss and re-acquisition."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from psn_daemon.config.loader import load_config
from psn_daemon.estimation.acquire import GridSearch
from psn_daemon.estimation.ekf import StepOut
from psn_daemon.estimation.supervisor import Supervisor, TrackState, chi2_upper
from psn_daemon.model.measurement import SensorArray
from psn_daemon.sim.scenario import loads_scenario
from psn_daemon.sim.world import World

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
CFG = load_config(CONFIG_DIR / "psn4.yaml")
RATE = 1000.0


def _world(waypoints: list[tuple[float, float, float]], lam: float, dur: float,
           seed: int = 1) -> World:
    wp = "\n".join(f"    - {{t: {t}, q1: {a}, q2: {b}}}" for t, a, b in waypoints)
    sc = loads_scenario(f"""spec: psn-scenario/1
name: supervisor_test
description: supervisor test
config: psn4.yaml
duration_s: {dur}
seed: {seed}
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
{wp}
reflectance: {{kind: constant, value: {lam}}}
truth: {{kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}}
""", base_dir=CONFIG_DIR)
    return World(sc, CFG)


def _run(sup: Supervisor, t: np.ndarray, Y: np.ndarray, X: np.ndarray | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """States and position errors (mm, NaN where no track) of a run."""
    st = np.zeros(len(t), dtype=int)
    err = np.full(len(t), np.nan)
    for k in range(len(t)):
        st[k] = sup.step(float(t[k]), Y[k])
        tr = sup.track
        if tr is not None and X is not None:
            err[k] = float(np.hypot(tr.out.x[0] - X[k, 0], tr.out.x[2] - X[k, 2]))
    return st, err


def _sample(w: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(0.0, w.duration_s, 1.0 / RATE)
    return t, w.sample(t[:, None], w.rng()), w.object_state(t).as_vector()


def _first(mask: np.ndarray, start: int = 0) -> int:
    idx = np.flatnonzero(mask[start:])
    assert idx.size, "never happened"
    return start + int(idx[0])


def test_chi2_upper_matches_scipy() -> None:
    for dof in (10, 50, 200, 400, 800):
        for p in (0.99, 0.999, 0.9999):
            exact = stats.chi2.ppf(p, dof)
            assert abs(chi2_upper(dof, p) - exact) / exact < 0.015


def test_grid_finds_a_noiseless_object_within_a_step() -> None:
    grid = GridSearch(SensorArray.from_config(CFG))
    w = _world([(0.0, -12.0, 85.0), (1.0, -12.0, 85.0)], lam=0.4, dur=1.0)
    y = w.response(0.0)
    best = grid.search(y, CFG.r_diag(), k=3)[0]
    # the grid's step is 4 mm and eq. (1) differs from the truth's Fig. 2 biases by a few %
    assert abs(best.q1 + 12.0) <= 6.0 and abs(best.q2 - 85.0) <= 8.0
    assert 0.25 < best.lam < 0.6


def test_no_object_never_tracks_through_noise_ambient_steps_and_stuck_sensors() -> None:
    rng = np.random.default_rng(3)
    n = 40_000
    Y = np.round(rng.normal(0.0, 1.0, (n, 4)) / 0.25) * 0.25
    Y[8_000:] += 12.0             # an ambient step on every channel, twice the threshold
    Y[16_000:] += 0.5 * np.sin(np.arange(n - 16_000) * 0.628)[:, None]  # 100 Hz flicker
    Y[20_000:, 2] = 37.0          # a sensor stuck at a constant value
    Y[30_000:, 1] = 60.0          # and a second one
    sup = Supervisor(CFG)
    st, _ = _run(sup, np.arange(n) / RATE, Y)
    assert not (st == TrackState.TRACKING).any(), sup.events[:5]
    assert sup.stuck == [False, True, True, False]
    assert sup.common_mode_steps >= 1


@pytest.mark.parametrize(("q1", "lam"), [(-15.0, 1.0), (0.0, 0.3), (15.0, 0.5)])
def test_an_object_entering_is_acquired_without_x0(q1: float, lam: float) -> None:
    w = _world([(0.0, q1, 320.0), (0.5, q1, 320.0), (1.5, q1, 90.0), (3.0, q1, 90.0)],
               lam=lam, dur=3.0)
    t, Y, X = _sample(w)
    sup = Supervisor(CFG, use_x0=False)
    st, err = _run(sup, t, Y, X)
    # a white object is seen from far beyond the field (q2 <= 120 mm); time runs from when it
    # is both seen and in the field
    seen = max(_first(st == TrackState.ACQUIRING), _first(X[:, 2] <= 120.0))
    locked = _first(st == TrackState.TRACKING, seen)
    assert (locked - seen) / RATE <= 0.3, sup.events
    # once the object has stopped, the lock holds and is accurate
    rest = t >= 2.0
    assert (st[rest] == TrackState.TRACKING).all(), sup.events
    assert np.nanmax(err[rest]) < 1.5


def test_an_object_leaving_is_lost_within_50_ms_of_the_noise_floor() -> None:
    w = _world([(0.0, 5.0, 80.0), (1.5, 5.0, 80.0), (2.5, 5.0, 320.0), (4.0, 5.0, 320.0)],
               lam=1.0, dur=4.0)
    t, Y, X = _sample(w)
    sup = Supervisor(CFG)
    st, _ = _run(sup, t, Y, X)
    assert (st[500:1500] == TrackState.TRACKING).all()
    # the noise floor: every sensor's true signal below its presence threshold
    floor = _first((w.response(t[:, None]) < sup.scfg.presence_sigma).all(axis=1), 1500)
    gone = _first(np.isin(st, (TrackState.LOST, TrackState.NO_OBJECT)), 1500)
    assert (gone - floor) / RATE <= 0.05
    assert not (st[gone:] == TrackState.TRACKING).any()
    assert st[-1] == TrackState.NO_OBJECT
    reasons = [e.reason for e in sup.events if e.new == TrackState.LOST]
    assert reasons, sup.events


def test_an_occlusion_of_two_sensors_is_lost_and_reacquired() -> None:
    w = _world([(0.0, 0.0, 75.0), (3.0, 0.0, 75.0)], lam=0.8, dur=3.0)
    t, Y, X = _sample(w)
    occ = (t >= 1.0) & (t < 1.2)
    Y[occ, :2] = np.round(np.random.default_rng(5).normal(0.0, 1.0, (occ.sum(), 2)) / 0.25) * 0.25
    sup = Supervisor(CFG)
    st, err = _run(sup, t, Y, X)
    back = _first(t >= 1.2)
    assert (st[back - 1] != TrackState.TRACKING) or (err[back - 1] < 3.0)
    relock = _first(st == TrackState.TRACKING, back)
    assert (relock - back) / RATE <= 0.2, sup.events
    assert np.nanmax(err[relock + 200:]) < 1.0


def test_restart_drops_the_track_with_an_event() -> None:
    w = _world([(0.0, 0.0, 70.0), (1.0, 0.0, 70.0)], lam=1.0, dur=1.0)
    t, Y, _ = _sample(w)
    sup = Supervisor(CFG)
    _run(sup, t[:500], Y[:500])
    assert sup.state == TrackState.TRACKING
    sup.restart(0.5, "board reboot detected")
    assert sup.state == TrackState.NO_OBJECT and sup.track is None
    assert sup.events[-1].reason == "board reboot detected"
    st, _ = _run(sup, t[500:], Y[500:])
    assert st[-1] == TrackState.TRACKING


def test_published_state_says_what_is_known() -> None:
    w = _world([(0.0, 5.0, 80.0), (1.0, 5.0, 80.0), (1.6, 5.0, 330.0), (2.5, 5.0, 330.0)],
               lam=1.0, dur=2.5)
    t, Y, _ = _sample(w)
    sup = Supervisor(CFG)
    x, P = sup.published()
    assert np.isnan(x).all() and np.isnan(P).all()          # nothing seen yet
    last_track = None
    frozen = None
    for k in range(len(t)):
        st = sup.step(float(t[k]), Y[k])
        if st == TrackState.TRACKING:
            last_track = sup.published()
            frozen = None
        elif st == TrackState.LOST:
            x, P = sup.published()
            assert last_track is not None and np.isfinite(x).all()
            if frozen is None:      # the lock of the sample that lost it, close to the last one
                frozen = (x, P)
                assert np.hypot(x[0] - last_track[0][0], x[2] - last_track[0][2]) < 5.0
            np.testing.assert_array_equal(x, frozen[0])     # and frozen from then on
            np.testing.assert_array_equal(P, frozen[1])
    assert frozen is not None
    assert sup.state == TrackState.NO_OBJECT
    assert np.isnan(sup.published()[0]).all()


def test_covariance_covers_the_error_while_tracking_a_moving_object() -> None:
    """Enter, stop, swing sideways, leave: while TRACKING the error lies within 3 sigma of the
    published P on at least 99 % of samples, per axis."""
    w = _world([(0.0, 10.0, 300.0), (0.8, 10.0, 300.0), (1.6, 0.0, 90.0), (2.4, 0.0, 90.0),
                (3.0, -12.0, 75.0), (3.6, 12.0, 75.0), (4.2, 0.0, 90.0), (5.0, 10.0, 300.0),
                (5.5, 10.0, 300.0)], lam=0.7, dur=5.5)
    t, Y, X = _sample(w)
    sup = Supervisor(CFG)
    inside = []
    for k in range(len(t)):
        if sup.step(float(t[k]), Y[k]) == TrackState.TRACKING:
            x, P = sup.published()
            inside.append(abs(x[0] - X[k, 0]) <= 3.0 * np.sqrt(P[0, 0])
                          and abs(x[2] - X[k, 2]) <= 3.0 * np.sqrt(P[2, 2]))
    assert len(inside) > 2500
    assert np.mean(inside) >= 0.99


def test_the_lock_of_an_object_that_vanishes_is_where_it_was() -> None:
    """The object is whisked away in one sample: the frozen lock is its last position, not
    where the filter went while following the vanishing signals."""
    w = _world([(0.0, 0.0, 70.0), (2.0, 0.0, 70.0)], lam=1.0, dur=2.0)
    t, Y, _ = _sample(w)
    gone = t >= 1.0
    Y[gone] = np.round(np.random.default_rng(9).normal(0.0, 1.0, Y[gone].shape) / 0.25) * 0.25
    sup = Supervisor(CFG)
    st, _ = _run(sup, t, Y)
    assert st[999] == TrackState.TRACKING and (st[1000:1100] == TrackState.LOST).any()
    k = int(np.flatnonzero(st == TrackState.LOST)[0])
    sup2 = Supervisor(CFG)                     # the same run, stopped at the loss
    _run(sup2, t[:k + 1], Y[:k + 1])
    x, _ = sup2.published()
    assert sup2.state == TrackState.LOST
    assert abs(x[0]) < 1.0 and abs(x[2] - 70.0) < 1.0


def _tracking_supervisor(n_state: int) -> tuple[Supervisor, np.ndarray, np.ndarray]:
    """A supervisor of an ``n_state`` model (5: the paper's cylinder; 6: the cylinder with its
    radius estimated, x[5]) tracking a still object, and the frames that follow."""
    cfg = CFG if n_state == 5 else dataclasses.replace(
        CFG, object=dataclasses.replace(CFG.object, model="cylinder_radius"))
    w = _world([(0.0, 0.0, 70.0), (1.0, 0.0, 70.0)], lam=1.0, dur=1.0)
    t, Y, _ = _sample(w)
    sup = Supervisor(cfg)
    _run(sup, t[:400], Y[:400])
    assert sup.state == TrackState.TRACKING and sup.n_state == n_state, sup.events
    assert sup.track is not None and len(sup.track.ekf.p_tuple) == n_state * (n_state + 1) // 2
    return sup, t[400:], Y[400:]


def _after_step(sup: Supervisor, edit: Callable[[np.ndarray], None]) -> None:
    """Make the tracked filter's next step end with its P edited in place by ``edit``: what
    the supervisor's checks read after that step."""
    tr = sup.track
    assert tr is not None
    ekf, real = tr.ekf, tr.ekf.step_into

    def step_into(t: float, y: np.ndarray, out: StepOut) -> StepOut:
        real(t, y, out)
        P = ekf.P
        edit(P)
        t_filter = ekf.t
        ekf.reset(x0=ekf.x, P0=P)         # (reset forgets the time origin: restored)
        ekf.t = t_filter
        out.P[:] = P
        return out

    ekf.step_into = step_into  # type: ignore[method-assign]


@pytest.mark.parametrize("n_state", [5, 6])
def test_the_divergence_check_reads_the_diagonal_of_the_models_packed_p(n_state: int) -> None:
    sup, _, _ = _tracking_supervisor(n_state)
    tr = sup.track
    assert tr is not None
    P = np.diag(np.arange(1.0, n_state + 1.0))
    P[0, 1:] = P[1:, 0] = 0.01                 # distinct off-diagonal entries
    tr.ekf.reset(x0=tr.ekf.x, P0=P)
    assert tr.p_diag(tr.ekf.p_tuple) == tuple(np.diag(P).tolist())
    assert tr.ekf.p_tuple[tr.i22] == P[2, 2]


@pytest.mark.parametrize(("n_state", "k"), [(5, 3), (5, 4), (6, 3), (6, 4), (6, 5)])
def test_a_non_finite_variance_is_a_divergence_for_every_state(n_state: int, k: int) -> None:
    """A NaN or inf on P's diagonal, including a 6-state model's lambda and radius variances
    (packed 18 and 20 of 21), loses the track as diverged at the sample it appears."""
    sup, t, Y = _tracking_supervisor(n_state)

    def edit(P: np.ndarray) -> None:
        P[k, k] = np.inf if k % 2 else np.nan

    _after_step(sup, edit)
    assert sup.step(float(t[0]), Y[0]) == TrackState.LOST
    assert sup.diverged == 1
    assert sup.events[-1].level == "ERROR" and "non-finite" in sup.events[-1].reason


def test_a_six_state_track_with_a_huge_range_variance_is_lost() -> None:
    sup, t, Y = _tracking_supervisor(6)

    def edit(P: np.ndarray) -> None:
        P[2, 2] = 1.0e4                        # q2 sigma 100 mm

    _after_step(sup, edit)
    assert sup.step(float(t[0]), Y[0]) == TrackState.LOST
    assert sup.diverged == 0 and "position sigma" in sup.events[-1].reason


def test_large_off_diagonal_entries_of_a_six_state_p_are_not_a_divergence() -> None:
    """Off-diagonal entries as large as a float holds, where a 5-state P has its (1,1), (3,3)
    and (4,4) variances (packed 5, 12, 14: a 6-state P's (0,5), (2,3) and (2,5)), with a fine
    diagonal: neither diverged nor lost (the position sigma reads P[0,0] and P[2,2])."""
    sup, t, Y = _tracking_supervisor(6)

    def edit(P: np.ndarray) -> None:
        for i, j in ((0, 5), (2, 3), (2, 5)):
            P[i, j] = P[j, i] = 8.0e307

    _after_step(sup, edit)
    assert sup.step(float(t[0]), Y[0]) == TrackState.TRACKING, sup.events[-1]
    assert sup.diverged == 0


@pytest.mark.parametrize(("q1", "lam", "seed"), [(-20.0, 0.2, None), (-20.0, 0.2, 5),
                                                 (0.0, 1.0, 2)])
def test_an_object_approaching_to_the_edge_of_the_field_is_locked_in_time(
        q1: float, lam: float, seed: int | None) -> None:
    """The experiment's entering path to q2 = 120 mm: a dark object at the side rises slowly
    in one line of sight before the others (true signals 6.9, 1.6, 9.1, 7.0 mV at rest,
    against a 6 mV threshold) and must not be absorbed into the baselines meanwhile; a white
    one, seen from 200 mm on, must not be locked while the filter's lag hides in lambda."""
    from psn_daemon.experiments.supervisor import (
        ENTER_BOUND_S,
        _scenario,
        check_enter,
        enter_world,
        supervised_run,
    )
    from psn_daemon.experiments.supervisor import SCENARIO_DIR as SCEN

    base = _scenario("supervisor_enter", SCEN)
    cfg = load_config(base.config_path)
    r = supervised_run(enter_world(base, cfg, q1, lam, 120.0), cfg, use_x0=False, seed=seed)
    assert check_enter(r).value <= ENTER_BOUND_S, r.events


def test_baselines_rise_no_faster_than_ambient_drift_and_fall_freely() -> None:
    from psn_daemon.estimation.supervisor import BASELINE_RISE_MV_S

    rng = np.random.default_rng(11)
    n = 3000
    Y = np.round(rng.normal(0.0, 1.0, (n, 4)) / 0.25) * 0.25
    Y[:, 2] += np.linspace(0.0, 5.0, n)       # one sensor rising by 5 mV over 3 s, sub-threshold
    sup = Supervisor(CFG)
    st, _ = _run(sup, np.arange(n) / RATE, Y)
    assert (st == TrackState.NO_OBJECT).all()
    assert sup.baseline[2] <= BASELINE_RISE_MV_S * n / RATE + 0.05
    Y2 = np.round(rng.normal(0.0, 1.0, (n, 4)) / 0.25) * 0.25 - 4.0    # darkness: 4 mV lower
    _run(sup, (n + np.arange(n)) / RATE, Y2)
    assert np.all(np.abs(np.array(sup.baseline) + 4.0) < 0.5)
