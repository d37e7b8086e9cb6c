"""The paper's experiments (Sec. 4.1-4.3) in simulation meet their bounds with our default tuning.

Fixed seeds (each scenario's own), the mismatched ``fig2`` truth, 1 mV noise, 1 kHz. Horizons
are shortened where the bound does not need the full run, to keep the suite fast.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from psn_daemon.cli.main import main
from psn_daemon.config import load_config
from psn_daemon.experiments.paper import EXPERIMENTS, ExperimentResult, convergence_time, run_experiment
from psn_daemon.experiments.runner import with_tuning

ROOT = Path(__file__).resolve().parent.parent
CFG = load_config(ROOT / "config" / "psn4.yaml")


def _metric(res: ExperimentResult, start: str) -> float:
    (m,) = [m for m in res.metrics if m.name.startswith(start)]
    return m.value


@pytest.fixture(scope="module")
def e41() -> ExperimentResult:
    return run_experiment("4.1", cfg=CFG, duration_s=6.0)


@pytest.fixture(scope="module")
def e42() -> ExperimentResult:
    return run_experiment("4.2", cfg=CFG, duration_s=16.0)


@pytest.fixture(scope="module")
def e43() -> ExperimentResult:
    return run_experiment("4.3", cfg=CFG, duration_s=14.0)


def test_4_1_stationary_converges_from_20_mm(e41: ExperimentResult) -> None:
    r = e41.run
    e0 = np.array(EXPERIMENTS["4.1"].x0) - r.truth[0]
    assert abs(e0[0]) >= 20.0 and abs(e0[2]) >= 20.0          # initial error in each axis
    tc = convergence_time(r.t, r.position_error, 0.5)
    assert tc < 1.0
    after = r.t >= 3.0
    assert r.position_error[after].max() < 0.5
    assert np.abs(r.error[after, 4] / r.truth[after, 4]).max() < 0.05
    speed = np.hypot(r.estimate[after, 1], r.estimate[after, 3])
    assert np.sqrt(np.mean(speed**2)) < 5.0                      # mm/s, "converged to zero"
    assert e41.passed


def test_4_2_black_then_white(e42: ExperimentResult) -> None:
    r = e42.run
    black = (r.t >= 5.0) & (r.t < 10.0)
    assert np.all(r.truth[black, 4] == pytest.approx(0.2))
    assert np.abs(r.error[black, 0]).max() < 1.0                 # lateral, mm
    assert np.abs(r.error[black, 2]).max() < 2.0                 # range, mm
    lam_rel = r.error[:, 4] / r.truth[:, 4]
    assert convergence_time(r.t, lam_rel, 0.05, 10.0) - 10.0 < 1.0
    late = r.t >= 12.0
    assert r.position_error[late].max() < 0.5
    assert e42.passed


def test_4_3_sinusoidal_approach(e43: ExperimentResult) -> None:
    r = e43.run
    assert np.ptp(r.truth[:, 0]) == pytest.approx(16.0, abs=0.01)   # 8 mm amplitude
    tc = _metric(e43, "convergence time")
    assert tc < 10.0
    after = r.t >= tc
    assert np.sqrt(np.mean(r.position_error[after] ** 2)) <= 1.0
    assert e43.passed


def test_convergence_time() -> None:
    t = np.arange(10.0)
    err = np.array([5, 3, 0.1, 2, 0.2, 0.1, 0.1, 0.3, 0.1, 0.0])
    assert convergence_time(t, err, 0.5) == 4.0
    assert convergence_time(t, err, 10.0) == 0.0
    assert math.isinf(convergence_time(t, np.ones(10), 0.5))
    assert convergence_time(t, err, 0.5, t_from=5.0) == 5.0


def test_paper_tuning_is_the_papers_q_and_r() -> None:
    p = with_tuning(CFG, "paper")
    assert p.filter.process_noise.model == "per_step"
    assert p.filter.process_noise.per_step == (1.0, 2.0, 0.1, 0.5, 0.001)
    np.testing.assert_array_equal(p.r_diag(), np.ones(4))
    assert with_tuning(CFG, "default") is CFG
    with pytest.raises(ValueError, match="unknown tuning"):
        with_tuning(CFG, "mine")


def test_run_result_columns(e41: ExperimentResult) -> None:
    cols = e41.run.columns()
    n = e41.run.t.size
    assert {"t", "true_q1", "est_lambda", "sigma_q2", "y_s1", "nis"} <= set(cols)
    assert all(v.shape == (n,) for v in cols.values())


def test_cli_writes_table_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["experiments", "--only", "4.1", "--tuning", "default", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "max position error, 2nd half" in out and "pass" in out and "FAIL" not in out
    png = tmp_path / "fig4_stationary_default.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fast_and_reference_filters_agree() -> None:
    """The experiments run FastEkf; on a short stretch it matches the reference Ekf."""
    from psn_daemon.experiments.runner import run_offline
    from psn_daemon.sim import World, load_scenario

    w = World(load_scenario(ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml"), CFG)
    x0 = np.array(EXPERIMENTS["4.3"].x0)
    a = run_offline(w, CFG, x0=x0, duration_s=0.5, fast=True)
    b = run_offline(w, CFG, x0=x0, duration_s=0.5, fast=False)
    np.testing.assert_allclose(a.estimate, b.estimate, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.sigma, b.sigma, rtol=1e-6, atol=1e-9)


def test_psn4_layout_is_observable_over_the_working_range() -> None:
    """What config/psn4.yaml's layout comment claims, measured by tools/observability.py."""
    import importlib.util

    import yaml

    from psn_daemon.config.loader import loads_config
    from psn_daemon.model.measurement import SensorArray, measure

    spec = importlib.util.spec_from_file_location("observability", ROOT / "tools" / "observability.py")
    assert spec is not None and spec.loader is not None
    ob = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("observability", ob)     # its dataclasses resolve their module by name
    spec.loader.exec_module(ob)
    res = ob.analyse(ROOT / "config" / "psn4.yaml", 12.0, 40.0, 150.0, 2.0)
    assert np.nanmin(res["n_valid"]) == 4
    assert np.nanmin(res["smin"]) > 0.01
    assert np.nanmax(res["cond"]) < 120.0
    # The first layout (inner pair at 85/95 deg) was singular near q1 = 0, q2 = 125 mm.
    raw = yaml.safe_load((ROOT / "config" / "psn4.yaml").read_text())
    raw["sensors"][1]["alpha_deg"], raw["sensors"][2]["alpha_deg"] = 85.0, 95.0
    old = SensorArray.from_config(loads_config(yaml.safe_dump(raw)))
    sv = min(np.linalg.svd(measure(np.array([0.0, 0, q2, 0, 1.0]), old).H[:, [0, 2, 4]]
                           * np.array([1, 1, 0.01]), compute_uv=False)[-1]
             for q2 in np.arange(120.0, 130.0, 0.25))
    assert sv < 0.002


def test_default_p0_is_honest_and_paper_tuning_is_the_plain_ekf() -> None:
    """psn4's P0 states a 20 mm sigma on position (the experiments start 20-25 mm off) and
    the default update iterates; the paper preset stays the paper's single eq. (5) update."""
    f = CFG.filter
    assert f.p0[0] >= 400.0 and f.p0[2] >= 400.0 and f.p0[4] == pytest.approx(0.25)
    assert f.update_iterations > 1
    assert with_tuning(CFG, "paper").filter.update_iterations == 1


def test_plain_ekf_from_the_honest_p0_is_lost_and_the_iterated_one_is_not() -> None:
    """Why the default iterates: from 4.1's start with P0 = 400 mm², the paper's single update
    overshoots out of the model's domain at the first sample and never updates again."""
    plain = run_experiment("4.1", cfg=CFG, tuning="paper", duration_s=0.2)
    assert (plain.run.n_used[1:] == 0).all()
    assert plain.run.position_error[-1] > 20.0
    it = run_experiment("4.1", cfg=CFG, duration_s=0.2)
    assert (it.run.n_used == 4).all() and it.run.position_error[0] < 1.0
