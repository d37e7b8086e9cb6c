"""The calibration grid sweep (paper Sec. 2.2) and what the board reports while it runs."""

from __future__ import annotations

import numpy as np
import pytest
from test_sim_board import ROOT, SCEN, Host, make_scenario

import firmware_protocol as fp
from psn_daemon.config.loader import load_config
from psn_daemon.errors import ConfigError
from psn_daemon.sim.board import SimBoard
from psn_daemon.sim.electronics import counts_to_mv
from psn_daemon.sim.scenario import load_scenario
from psn_daemon.sim.sweep import apply_sweep

PSN4 = load_config(ROOT / "config" / "psn4.yaml")


def test_shipped_calibration_sweep_covers_the_papers_grid() -> None:
    sc = apply_sweep(load_scenario(SCEN / "calibration_sweep.yaml"), PSN4)
    traj = sc.trajectory
    pts = traj.points()
    u, w = pts[:, 0], pts[:, 1]
    assert (u.min(), u.max()) == (-45.0, 45.0)
    assert w.max() == 250.0 and w.min() > PSN4.object.radius      # never at or behind contact
    assert np.all(np.abs(np.diff(pts, axis=0)).sum(axis=1) == 1.0)  # serpentine: 1 mm moves
    assert len(np.unique(pts, axis=0)) == len(pts) == 91 * 217
    assert sc.duration_s == pytest.approx(len(pts) * 0.02)
    assert sc.duration_s <= 3600.0


def test_each_grid_point_is_held_for_its_dwell() -> None:
    sc = apply_sweep(load_scenario(SCEN / "calibration_sweep.yaml"), PSN4)
    traj = sc.trajectory
    k = np.array([0, 1, 500, 19746])
    for frac in (0.0, 0.5, 0.99):
        q1, v1, q2, v2 = traj.state((k + frac) * 0.02)
        uu, ww = traj.to_sensor_frame(q1, q2)
        assert np.allclose(np.column_stack([uu, ww]), traj.points()[k], atol=1e-9)
        assert np.all(v1 == 0) and np.all(v2 == 0)


def test_sweep_with_moves_interpolates_and_reports_velocity() -> None:
    sc = make_scenario(extra="sweep: {sensor: s1, lateral_mm: [0, 2], range_mm: [60, 61], "
                             "dwell_s: 0.1, move_s: 0.1}\n")
    traj = apply_sweep(sc, PSN4).trajectory
    q1, v1, q2, v2 = traj.state(np.array([0.15]))
    u, w = traj.to_sensor_frame(q1, q2)
    assert u[0] == pytest.approx(0.5) and w[0] == pytest.approx(60.0)
    assert np.hypot(v1[0], v2[0]) == pytest.approx(10.0)        # 1 mm in 0.1 s


def test_sweep_streams_truth_on_the_grid_and_the_swept_channel_sees_the_cylinder() -> None:
    sc = make_scenario(extra="sweep: {sensor: s2, lateral_mm: [-4, 4], range_mm: [60, 64], "
                             "step_mm: 2.0, dwell_s: 0.05}\n")
    with SimBoard(sc, fast=True) as board:
        host = Host(board.port)
        seq = host.send(fp.GetInfo())
        info = host.until(lambda f: isinstance(f.msg, fp.Info)).msg
        host.reply(seq)
        assert isinstance(host.command(fp.Start(1000, 0xF)), fp.Ack)
        host.until(lambda f: isinstance(f.msg, fp.Status) and f.msg.state == fp.BoardState.IDLE, 20)
        host.close()
        world, traj = board.world, board.scenario.trajectory
    truths, samples = host.of(fp.SimTruth), host.samples()
    assert len(samples) == 15 * 50
    u, w = traj.to_sensor_frame([t.q1 for t in truths], [t.q2 for t in truths])
    grid = {(a, b) for a in (-4.0, -2.0, 0.0, 2.0, 4.0) for b in (60.0, 62.0, 64.0)}
    seen = {(round(a, 6), round(b, 6)) for a, b in zip(u, w, strict=True)}
    assert seen == grid
    counts = np.array([s.counts[1] for s in samples], float)
    gains = np.array([s.gain_idx[1] for s in samples])
    y = counts_to_mv(counts, gains, info.full_scale_mv, info.adc_bits, info.gains)
    h = world.sensor_response("s2", u, w)
    settled = np.arange(len(y)) % 50 >= 3             # drop 3 sweeps after each jump
    assert np.abs(y - h)[settled].max() < 6.0        # ~1 mV noise + ~1 mV ambient on ~100 mV
    assert h.min() > 50.0


def test_sweep_of_an_unknown_sensor_names_the_key() -> None:
    sc = make_scenario(extra="sweep: {sensor: s9}\n")
    with pytest.raises(ConfigError, match=r"sweep\.sensor: names no sensor .*s1, s2, s3, s4"):
        SimBoard(sc, fast=True)


@pytest.mark.parametrize("text, fragment", [
    ("sweep: {lateral_mm: [0, 1]}\n", r"sweep\.sensor: missing required key"),
    ("sweep: {sensor: s1, range_mm: [50, 40]}\n", r"high > low"),
    ("sweep: {sensor: s1, step_mm: 0.1, dwell_s: 1.0}\n", r"more than 3600 s"),
])
def test_sweep_section_errors(text: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        make_scenario(extra=text)
