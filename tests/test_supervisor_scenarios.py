"""The supervisor's checks (psn_daemon.experiments.supervisor): the metrics measure what they
claim on synthetic state sequences, and a short run of the supervisor scenarios meets the
bounds users rely on."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from psn_daemon.cli.experiments import _write_supervisor_markdown
from psn_daemon.config.loader import load_config
from psn_daemon.experiments.paper import run_experiment
from psn_daemon.experiments.supervisor import (
    ENTER_BOUND_S,
    LOCK_ERR_MM,
    Check,
    SupervisedRun,
    SupervisorReport,
    acquisition_latency,
    check_enter,
    leave_latency,
    noise_floor_index,
    outside_3sigma,
    position_crlb,
    reacquisition_latency,
    run_checks,
    tracking_entries,
)
from psn_daemon.messages import TrackState
from psn_daemon.model.measurement import SensorArray, measure

NO, ACQ, TRK, LOST = (int(s) for s in (TrackState.NO_OBJECT, TrackState.ACQUIRING,
                                        TrackState.TRACKING, TrackState.LOST))
T = np.arange(200) / 1000.0
CONFIG = Path(__file__).resolve().parent.parent / "config" / "psn4.yaml"
THR = np.array([6.0, 6.0])


def _states(*spans: tuple[int, int]) -> np.ndarray:
    """A state sequence of len(T) from (state, up to index) spans."""
    out = np.empty(len(T), dtype=np.int8)
    k = 0
    for st, end in spans:
        out[k:end] = st
        k = end
    assert k == len(T)
    return out


def _signal(floor_at: int) -> np.ndarray:
    """Two sensors well above the threshold until ``floor_at``, one of them just above it
    for a while longer before it, then both at the noise floor."""
    s = np.full((len(T), 2), 50.0)
    s[floor_at - 10:floor_at, 0] = 1.0
    s[floor_at - 10:floor_at, 1] = 6.5
    s[floor_at:] = 0.5
    return s


def test_noise_floor_needs_every_sensor_below_its_threshold() -> None:
    assert noise_floor_index(_signal(80), THR) == 80
    assert noise_floor_index(_signal(80), THR, start=120) == 120
    assert noise_floor_index(np.full((len(T), 2), 9.0), THR) == -1


def test_leave_latency_counts_from_the_floor_to_the_last_drop() -> None:
    sig = _signal(80)
    # dropped 15 ms after the floor
    assert leave_latency(T, _states((TRK, 95), (LOST, 200)), sig, THR) == pytest.approx(0.015)
    # dropped before the floor: no latency
    assert leave_latency(T, _states((TRK, 60), (LOST, 200)), sig, THR) == 0.0
    # a false re-lock after the drop counts: latency runs to the drop after it
    st = _states((TRK, 85), (LOST, 100), (TRK, 130), (NO, 200))
    assert leave_latency(T, st, sig, THR) == pytest.approx(0.050)
    # still tracking at the end, or the signals never reach the floor: never
    assert leave_latency(T, _states((TRK, 200)), sig, THR) == math.inf
    assert leave_latency(T, _states((LOST, 200)), np.full((200, 2), 9.0), THR) == math.inf
    # the search starts at t_from: an earlier floor does not count
    sig2 = sig.copy()
    sig2[20:30] = 0.0
    assert leave_latency(T, _states((TRK, 95), (LOST, 200)), sig2, THR, t_from=0.05) == \
        pytest.approx(0.015)


def test_acquisition_latency_runs_from_seen_and_in_field_to_an_accurate_lock() -> None:
    q2 = np.linspace(300.0, 100.0, len(T))           # inside 120 mm from index 180
    inside = int(np.flatnonzero(q2 <= 120.0)[0])
    err = np.full(len(T), 5.0)
    err[inside + 7:] = 0.5
    # seen (ACQUIRING) long before the field: time runs from entering the field; TRACKING
    # with a large error does not count
    st = _states((NO, 50), (ACQ, inside + 3), (TRK, 200))
    assert acquisition_latency(T, st, err, q2) == pytest.approx(0.007)
    # in the field before it is seen: time runs from being seen
    q2b = np.full(len(T), 90.0)
    errb = np.where(np.arange(len(T)) >= 100, 0.2, 3.0)
    stb = _states((NO, 60), (ACQ, 90), (TRK, 200))
    assert acquisition_latency(T, stb, errb, q2b) == pytest.approx(0.040)
    # never seen, or never an accurate lock
    assert acquisition_latency(T, _states((NO, 200)), errb, q2b) == math.inf
    assert acquisition_latency(T, stb, np.full(len(T), 2.0), q2b) == math.inf


def test_reacquisition_latency() -> None:
    err = np.where(np.arange(len(T)) >= 150, 0.3, 4.0)
    st = _states((TRK, 100), (LOST, 140), (TRK, 200))
    assert reacquisition_latency(T, st, err, t_back=0.120) == pytest.approx(0.030)
    assert reacquisition_latency(T, _states((LOST, 200)), err, t_back=0.120) == math.inf


def test_outside_3sigma_counts_tracking_steps_only() -> None:
    n = len(T)
    truth = np.zeros((n, 5))
    var = np.full((n, 5), 1.0)                       # sigma 1 mm: 3 sigma is 3 mm
    x = np.zeros((n, 5))
    x[:10, 0] = 3.5                                  # q1 outside on 10 steps
    x[10:14, 2] = -3.01                              # q2 outside on 4 steps
    x[14:20, 2] = 2.99                               # inside
    x[150:, 0] = 50.0                                # outside but not TRACKING
    st = _states((TRK, 150), (LOST, 200))
    assert outside_3sigma(st, x, var, truth) == (10, 4, 150)
    x[20, 0] = np.nan                                # a NaN while TRACKING is outside
    assert outside_3sigma(st, x, var, truth)[0] == 11


def test_tracking_entries() -> None:
    assert tracking_entries(_states((TRK, 10), (LOST, 20), (TRK, 30), (NO, 200))) == 2
    assert tracking_entries(_states((NO, 200))) == 0


def test_the_paper_experiment_4_1_meets_its_bounds_through_the_supervisor() -> None:
    res = run_experiment("4.1", supervised=True)
    assert res.run.tuning == "supervised"
    assert res.passed, res.metrics


def test_a_short_run_of_the_supervisor_scenarios() -> None:
    rep = run_checks(grid=False, no_object_s=5.0)
    by = {(c.check.split(":")[0], c.scenario.split(" (")[0]): c for c in rep.checks}
    assert by["leave", "supervisor_leave"].passed
    assert by["leave", "supervisor_pass_by"].passed
    assert by["re-acquire", "supervisor_occlusion"].passed
    assert by["stuck sensor", "supervisor_stuck"].passed
    for name in ("supervisor_no_object", "supervisor_ambient_steps", "supervisor_no_object_10min"):
        c = next(c for c in rep.checks if c.scenario.startswith(name))
        assert c.value == 0.0 and c.passed
    enter = {c.scenario: c for c in rep.enter_cases}
    assert enter["supervisor_enter"].passed
    # the field's edge (q1 = 20 mm, q2 = 120 mm): within 1 mm only with calibrated betas
    assert enter["supervisor_edge_stop"].passed, enter["supervisor_edge_stop"]
    q1 = next(c for c in rep.checks if c.check.startswith("3 sigma: q1"))
    assert q1.passed and "TRACKING steps" in q1.scenario
    assert {name for name, *_ in rep.coverage} >= {"supervisor_leave", "supervisor_stuck"}


def test_the_supervisor_section_is_written_into_the_page(tmp_path: Path) -> None:
    page = tmp_path / "experiments.md"
    page.write_text("# The paper's experiments in simulation\n\nhand-written intro\n")
    rep = SupervisorReport(
        checks=(Check("leave: LOST/NO_OBJECT after the noise floor", "supervisor_leave", 0.011,
                      0.05, "s"),
                Check("enter (no x0), worst of 2 cases", "enter q1=0", math.inf, 0.3, "s")),
        enter_cases=(Check("enter", "enter q1=0", math.inf, 0.3, "s"),),
        coverage=(("supervisor_leave", 1, 3, 1000),))
    _write_supervisor_markdown(page, rep, None)
    text = page.read_text()
    assert "hand-written intro" in text
    assert "<!-- BEGIN supervisor" in text and "<!-- END supervisor -->" in text
    assert ("| leave: LOST/NO_OBJECT after the noise floor | supervisor_leave | 0.011 s "
            "| <= 0.05 s | pass |") in text
    assert "| enter q1=0 | never | <= 0.3 s | FAIL |" in text
    assert "| supervisor_leave | 1000 | 0.10 % | 0.30 % |" in text


def test_a_channel_back_from_an_outage_does_not_hide_a_common_mode_step() -> None:
    """An ambient step on every channel that ends one channel's outage (stuck at a reading,
    then overloaded: NaN): that channel returns with the others in one sample and must not
    count as an object that rose slowly, from an average it kept from before the outage. Seen
    in the ten-minute no-object run, where the uniform ~10 mV offset looks like a dark object
    at ~115 mm."""
    from psn_daemon.config import load_config
    from psn_daemon.estimation.supervisor import Supervisor

    cfg = load_config(Path(__file__).resolve().parent.parent / "config" / "psn4.yaml")
    rng = np.random.default_rng(5)
    n = 3000
    y = np.round(rng.normal(0.0, 1.0, (n, 4)) / 0.25) * 0.25
    y[1000:1500, 0] = 75.0             # stuck at a reading (the supervisor drops it) ...
    y[1500:2000, 0] = np.nan           # ... then overloaded
    y[2000:] += 10.0                   # the step that ends the overload, on every channel
    sup = Supervisor(cfg, use_x0=True)
    states = [sup.step(k / 1000.0, y[k]) for k in range(n)]
    assert all(s == TrackState.NO_OBJECT for s in states), sup.events
    assert sup.common_mode_steps >= 1 and not any(sup.stuck)


def test_position_crlb_inverts_the_frames_summed_fisher_information() -> None:
    cfg = load_config(CONFIG)
    x = np.array([0.0, 0.0, 120.0, 0.0, 0.2])
    one = position_crlb(cfg, x[None])
    # the same bound from eq. (1)'s h differentiated numerically over (q1, q2, lambda)
    arr = SensorArray.from_config(cfg)
    H = np.empty((arr.m, 3))
    for j, (k, d) in enumerate(((0, 1e-4), (2, 1e-4), (4, 1e-7))):
        hi, lo = x.copy(), x.copy()
        hi[k] += d
        lo[k] -= d
        H[:, j] = (measure(hi, arr).h - measure(lo, arr).h) / (2.0 * d)
    C = np.linalg.inv(H.T @ (H / cfg.r_diag()[:, None]))
    assert one == pytest.approx(math.sqrt(C[0, 0] + C[1, 1]), rel=1e-4)
    # 300 frames of a still object: a 300th of the information's inverse
    assert position_crlb(cfg, np.repeat(x[None], 300, axis=0)) == pytest.approx(
        one / math.sqrt(300.0), rel=1e-9)
    # a dark object ahead at the field's edge is beyond 1 mm in 0.3 s; at the side it is not
    assert position_crlb(cfg, np.repeat(x[None], 300, axis=0)) > LOCK_ERR_MM
    side = np.array([-20.0, 0.0, 120.0, 0.0, 0.2])
    assert position_crlb(cfg, np.repeat(side[None], 300, axis=0)) < LOCK_ERR_MM


def test_a_failing_enter_case_names_its_best_error_and_keeps_its_bound() -> None:
    cfg = load_config(CONFIG)
    n = 1000
    t = np.arange(n) / 1000.0
    truth = np.tile([0.0, 0.0, 120.0, 0.0, 0.2], (n, 1))
    state = np.full(n, ACQ, dtype=np.int8)
    x = truth + np.array([0.0, 0.0, 5.0, 0.0, 0.0])          # tracked 5 mm off: never < 1 mm
    run = SupervisedRun(name="case", t=t, truth=truth, signal=np.zeros((n, 4)),
                        y=np.zeros((n, 4)), state=state, x=x, var=np.ones((n, 5)),
                        threshold=np.full(4, 6.0), events=(), stuck=(False,) * 4,
                        nis=np.full(n, np.nan), n_used=np.zeros(n, dtype=int))
    c = check_enter(run, cfg)
    assert not c.passed and c.bound == ENTER_BOUND_S and c.value == math.inf
    best = position_crlb(cfg, truth[t <= ENTER_BOUND_S + 1e-9])
    assert c.scenario == f"case (CRLB-limited best error at 0.3 s: {best:.2f} mm)"
    ok = SupervisedRun(**{**run.__dict__, "state": np.full(n, TRK, dtype=np.int8), "x": truth})
    assert check_enter(ok, cfg).scenario == "case" and check_enter(ok, cfg).value == 0.0
