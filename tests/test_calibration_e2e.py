"""End to end (issue 7): a config calibrated from a simulated sweep of the Fig. 2-like truth
runs the paper's Sec. 4.1 experiment (stationary white cylinder) within its bounds:
position error < 0.5 mm after convergence and lambda within 5 %."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from psn_daemon.calibration.sweep import sweep_from_arrays, write_sweep_csv
from psn_daemon.cli.main import main
from psn_daemon.config import load_config
from psn_daemon.estimation.ekf import Ekf
from psn_daemon.sim.scenario import load_scenario
from psn_daemon.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
PSN4 = ROOT / "config" / "psn4.yaml"
SCENARIO = ROOT / "config" / "scenarios" / "paper_4_1_stationary.yaml"
#: The experiments module's Sec. 4.1 start: 21 mm off in q1, 25 mm in q2 and 40 % in lambda
#: (truth: q = (5, 70) mm, lambda = 1).
X0 = np.array([-16.0, 0.0, 95.0, 0.0, 0.6])


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> tuple[World, object]:
    """The 4.1 world (truth: fig2 with psn4's betas) and psn4 re-calibrated from a 1 mm sweep
    of that truth, merged through ``calibration:``."""
    tmp = tmp_path_factory.mktemp("cal")
    cfg_true = load_config(PSN4)
    world = World(load_scenario(SCENARIO), cfg_true)
    assert world.scenario.truth.kind == "fig2"
    u, w = np.meshgrid(np.arange(-45.0, 46.0), np.arange(0.0, 251.0))
    u, w = u.ravel(), w.ravel()
    rng = np.random.default_rng(2)
    sig = [world.sensor_sample(n, u, w, rng) for n in world.sensor_names]
    sweep = tmp / "sweep.csv"
    write_sweep_csv(sweep_from_arrays(world.sensor_names, [u] * 4, [w] * 4, sig,
                                      saturation_mv=world.truth.params.adc_full_scale_mv), sweep)
    assert main(["calibrate", str(sweep), "--config", str(PSN4), "--out", str(tmp / "cal.yaml")]) == 0
    conf = tmp / "psn4_calibrated.yaml"
    conf.write_text(PSN4.read_text() + "\ncalibration: cal.yaml\n")
    cfg_cal = load_config(conf)
    assert all(a.beta != b.beta for a, b in zip(cfg_cal.sensors, cfg_true.sensors, strict=True))
    return world, cfg_cal


def _run(world: World, cfg, duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A minimal offline run: World samples at the filter rate straight into the EKF."""
    rate = cfg.filter.rate_hz
    t = np.arange(int(duration_s * rate) + 1) / rate
    y = world.sample(t[:, None], np.random.default_rng(41))
    ekf = Ekf(cfg)
    ekf.reset(x0=X0.copy())
    est = np.array([ekf.step(float(tk), yk).x for tk, yk in zip(t, y, strict=True)])
    return t, est, world.object_state(t).as_vector()


def test_calibrated_config_meets_the_4_1_bounds(calibrated) -> None:
    world, cfg_cal = calibrated
    dur = 6.0
    t, est, truth = _run(world, cfg_cal, dur)
    late = t >= dur / 2
    pos_err = np.hypot(est[:, 0] - truth[:, 0], est[:, 2] - truth[:, 2])
    lam_err = np.abs(est[:, 4] / truth[:, 4] - 1.0)
    # The run starts 20+ mm off (psn4's iterated update is within ~1 mm after the first frame,
    # so the start is checked on x0, not on the first estimate).
    assert np.hypot(X0[0] - truth[0, 0], X0[2] - truth[0, 2]) > 20.0
    assert pos_err[late].max() < 0.5, pos_err[late].max()
    assert lam_err[late].max() < 0.05, lam_err[late].max()


def test_calibrated_config_through_the_experiments_scorer(calibrated) -> None:
    """The same run scored by the experiments module's Sec. 4.1 metrics."""
    paper = pytest.importorskip("psn_daemon.experiments.paper")
    from psn_daemon.experiments.runner import run_offline
    world, cfg_cal = calibrated
    ex = paper.EXPERIMENTS["4.1"]
    run = run_offline(world, cfg_cal, x0=np.array(ex.x0), duration_s=6.0)
    metrics = ex.score(run, 6.0)
    assert all(m.passed for m in metrics), [(m.name, m.value, m.bound) for m in metrics]
