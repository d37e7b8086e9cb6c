"""Calibration (issue 7, paper Sec. 2.2): sweep CSV, the eq. (1) fit, the Fig. 2 residual pattern,
the calibration file and the ``psn-daemon calibrate`` command's error handling."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from psn_daemon.calibration.fit import FitOptions, fit_sweep
from psn_daemon.calibration.sweep import (
    parse_sweep_csv,
    read_sweep_csv,
    sweep_from_arrays,
    write_sweep_csv,
)
from psn_daemon.cli.main import main
from psn_daemon.config import load_config
from psn_daemon.config.loader import load_calibration
from psn_daemon.errors import CalibrationError, InputError
from psn_daemon.sim.truth import TruthModel, TruthParams

ROOT = Path(__file__).resolve().parent.parent
PSN4 = ROOT / "config" / "psn4.yaml"

#: Deliberately not psn4's betas, so a fit that just returned the config's values would fail.
TRUE_BETA = np.array([
    [310000.0, 1.90, 0.95, 3.2],
    [520000.0, 2.10, 1.05, 6.5],
    [440000.0, 2.00, 0.90, 4.0],
    [380000.0, 1.95, 1.10, 5.5],
])


@pytest.fixture(scope="module")
def cfg():
    return load_config(PSN4)


def paper_grid(step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's sweep: -45 < u < 45 mm, 0 < w < 250 mm, on a ``step`` mm grid."""
    u, w = np.meshgrid(np.arange(-45.0, 45.0 + 1e-9, step), np.arange(0.0, 250.0 + 1e-9, step))
    return u.ravel(), w.ravel()


def make_sweep(cfg, kind: str, beta: np.ndarray, seed: int = 7, step: float = 1.0, **truth):
    tm = TruthModel(TruthParams(kind=kind, **truth), beta, cfg.object.radius)
    u, w = paper_grid(step)
    rng = np.random.default_rng(seed)
    sig = [tm.digitise(tm.response_uw(u, w, 1.0, sensor=i), rng) for i in range(tm.m)]
    return sweep_from_arrays(cfg.sensor_names[:tm.m], [u] * tm.m, [w] * tm.m, sig,
                             saturation_mv=tm.params.adc_full_scale_mv), tm


# -- fit ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("loss", ["soft_l1", "huber", "linear"])
def test_round_trip_eq1_truth_recovers_beta(cfg, loss: str) -> None:
    sweep, _ = make_sweep(cfg, "eq1", TRUE_BETA)
    res = fit_sweep(sweep, cfg.object.radius, FitOptions(loss=loss))
    for f, b in zip(res.fits, TRUE_BETA, strict=True):
        est, se = np.array(f.beta), np.array(f.stderr)
        assert np.all(se > 0) and np.all(np.isfinite(se))
        err = np.abs(est - b)
        ok = (err <= 0.01 * np.abs(b)) | (err <= 2.0 * se)
        assert ok.all(), (f.name, est, b, se)
        # The residuals are the truth's 1 mV noise (plus 0.25 mV quantisation), nothing more.
        cal = f.stats["calibrated"]
        assert 0.9 < cal.rms_mv < 1.1 and abs(cal.mean_mv) < 0.05
        assert 0.8 < f.noise_var < 1.25
        assert f.screening.n_fit == cal.n > 10_000
        assert not f.at_bound


def test_stderr_matches_scatter_of_repeated_fits(cfg) -> None:
    """The standard errors are honest: they match the spread of beta over independent sweeps."""
    beta = TRUE_BETA[:1]
    names = cfg.sensor_names[:1]
    ests, ses = [], []
    tm = TruthModel(TruthParams(kind="eq1", noise_rms_mv=3.0, adc_lsb_mv=0.0), beta, cfg.object.radius)
    u, w = paper_grid(3.0)
    for seed in range(12):
        y = tm.digitise(tm.response_uw(u, w, 1.0, sensor=0), np.random.default_rng(100 + seed))
        sw = sweep_from_arrays(names, [u], [w], [y], saturation_mv=tm.params.adc_full_scale_mv)
        f = fit_sweep(sw, cfg.object.radius, FitOptions(loss="linear")).fits[0]
        ests.append(f.beta)
        ses.append(f.stderr)
    ratio = np.std(ests, axis=0, ddof=1) / np.mean(ses, axis=0)
    assert np.all((ratio > 0.5) & (ratio < 1.8)), ratio


def test_mismatched_truth_shows_fig2_errors(cfg) -> None:
    """Against the Fig. 2-like truth, the fit is good in the calibrated region and the residuals
    are large beyond 65° and below 10 mm, as in the paper's Fig. 2."""
    sweep, _ = make_sweep(cfg, "fig2", np.array([s.beta for s in cfg.sensors]))
    res = fit_sweep(sweep, cfg.object.radius, FitOptions())
    for f in res.fits:
        cal, beyond, below = (f.stats[k] for k in ("calibrated", "beyond_angle", "below_distance"))
        assert cal.n > 10_000 and beyond.n > 500 and below.n > 300
        assert cal.rms_mv < 6.0
        assert beyond.rms_mv > 20 * cal.rms_mv, (f.name, beyond, cal)
        assert below.rms_mv > 100 * cal.rms_mv, (f.name, below, cal)
        # The model overshoots there: the true response collapses (knee, near-field roll-off).
        assert beyond.mean_mv < 0 and below.mean_mv < 0
        # Within the calibrated region, the error concentrates at its edges, not in the middle.
        core = np.isfinite(f.residual) & (np.abs(f.theta) < math.radians(45)) & (f.d > 20)
        core_rms = float(np.sqrt(np.mean(f.residual[core] ** 2)))
        assert core_rms < cal.rms_mv


def test_fit_region_all_is_available_and_worse_in_the_calibrated_region(cfg) -> None:
    sweep, _ = make_sweep(cfg, "fig2", np.array([s.beta for s in cfg.sensors[:1]]), step=2.0)
    sw1 = type(sweep)(sensors=sweep.sensors[:1])
    cal = fit_sweep(sw1, cfg.object.radius, FitOptions()).fits[0]
    allp = fit_sweep(sw1, cfg.object.radius, FitOptions(fit_region="all")).fits[0]
    assert allp.screening.n_outside_region == 0 < cal.screening.n_outside_region
    assert allp.stats["calibrated"].rms_mv > 3 * cal.stats["calibrated"].rms_mv


def test_screening_counts(cfg) -> None:
    r = cfg.object.radius
    sweep, _ = make_sweep(cfg, "eq1", TRUE_BETA[:1], step=2.0)
    s = sweep.sensors[0]
    y = s.signal.copy()
    y[:7] = np.nan
    sw = sweep_from_arrays(["s1"], [s.u], [s.w], [y], saturation_mv=2000.0)
    f = fit_sweep(sw, r, FitOptions()).fits[0]
    sc = f.screening
    finite = np.isfinite(y)
    lateral = finite & (np.abs(s.u) >= r) & (y < 2000.0)
    assert sc.n_non_finite == 7
    assert sc.n_saturated == int((finite & (y >= 2000.0)).sum()) > 0
    assert sc.n_lateral == int(lateral.sum()) > 0
    assert sc.n_contact > 0 and sc.n_domain == 0
    assert (sc.n_non_finite + sc.n_saturated + sc.n_lateral + sc.n_contact
            + sc.n_outside_region + sc.n_fit) == sc.n_total == s.n


# -- CSV ------------------------------------------------------------------------------------------


def test_csv_round_trip_and_gripper_frame(cfg, tmp_path: Path) -> None:
    sweep, _ = make_sweep(cfg, "eq1", TRUE_BETA, step=5.0)
    p = tmp_path / "sweep.csv"
    write_sweep_csv(sweep, p)
    back = read_sweep_csv(p, cfg)
    assert back.names == sweep.names
    for a, b in zip(sweep.sensors, back.sensors, strict=True):
        np.testing.assert_allclose(a.u, b.u)
        np.testing.assert_allclose(a.signal, b.signal, rtol=1e-5)
    # The same centres given in the gripper frame G come back in the sensor frame via ^Si T_G.
    s = cfg.sensors[2]
    a = s.alpha
    u, w = np.array([3.0, -7.5]), np.array([60.0, 90.0])
    q1 = s.x + w * math.cos(a) - u * math.sin(a)
    q2 = s.y + w * math.sin(a) + u * math.cos(a)
    rows = "".join(f"s3,{float(x)!r},{float(y)!r},10\n" for x, y in zip(q1, q2, strict=True))
    text = "sensor,q1,q2,signal\n" + rows
    g = parse_sweep_csv(text, cfg)["s3"]
    np.testing.assert_allclose(g.u, u, atol=1e-9)
    np.testing.assert_allclose(g.w, w, atol=1e-9)


def test_csv_counts_and_flags(cfg) -> None:
    text = ("# psn-sweep/1\n# full_scale_mv: 5000\n# adc_bits: 12\n# gains: [1, 4, 16]\n"
            "sensor,u,w,count,gain_idx\n"
            "s1,0,50,2048,0\n"     # 2048 * 5000/4096 / 1 = 2500 mV
            "s1,0,60,1024,2\n"     # 1024 * 5000/4096 / 16 = 78.125 mV
            "s1,0,70,4095,0\n")    # top code: saturated
    s = parse_sweep_csv(text, cfg)["s1"]
    np.testing.assert_allclose(s.signal[:2], [2500.0, 78.125])
    assert s.saturated.tolist() == [False, False, True]
    with pytest.raises(InputError, match="adc_bits"):
        parse_sweep_csv("# full_scale_mv: 5000\n# gains: [1]\nsensor,u,w,count,gain_idx\ns1,0,5,1,0\n", cfg)
    with pytest.raises(InputError, match="gain_idx"):
        parse_sweep_csv(text.replace("1024,2", "1024,3"), cfg)


@pytest.mark.parametrize(("text", "match"), [
    ("sensor,u,w,signal\ns1,0,abc,1\n", r":2: column 'w': expected a number, got 'abc'"),
    ("sensor,u,w,signal\ns9,0,5,1\n", r"sensor 's9' is not in the config"),
    ("sensor,u,w,signal\ns1,0,5\n", r":2: expected 4 fields, got 3"),
    ("sensor,x,y,signal\ns1,0,5,1\n", r"position columns"),
    ("sensor,u,w,volts\ns1,0,5,1\n", r"'signal' \(mV\) or 'count,gain_idx'"),
    ("# only a comment\n", r"no header line"),
    ("sensor,u,w,signal\n", r"no data rows"),
])
def test_csv_errors_name_the_line(cfg, text: str, match: str) -> None:
    with pytest.raises(InputError, match=match):
        parse_sweep_csv(text, cfg, source="sw.csv")


# -- command line ---------------------------------------------------------------------------------


def _write_sweep(cfg, tmp_path: Path, kind: str = "eq1", step: float = 2.0) -> Path:
    sweep, _ = make_sweep(cfg, kind, TRUE_BETA, step=step)
    p = tmp_path / "sweep.csv"
    write_sweep_csv(sweep, p)
    return p


def test_cli_writes_a_calibration_the_config_merges(cfg, tmp_path: Path, capsys) -> None:
    sweep = _write_sweep(cfg, tmp_path)
    out = tmp_path / "calibration.yaml"
    rc = main(["calibrate", str(sweep), "--config", str(PSN4), "--out", str(out),
               "--plots", str(tmp_path / "plots"), "--rrd", str(tmp_path / "cal.rrd")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "beta1" in text and "calibrated" in text and "beyond_angle" in text
    cal = load_calibration(out)
    assert set(cal) == set(cfg.sensor_names)
    # A config that names the file takes its betas and noise_var over its own.
    conf = tmp_path / "psn.yaml"
    conf.write_text(PSN4.read_text() + "\ncalibration: calibration.yaml\n")
    merged = load_config(conf)
    for s, b in zip(merged.sensors, TRUE_BETA, strict=True):
        assert s.beta == pytest.approx(tuple(cal[s.name][k] for k in ("beta1", "beta2", "beta3", "beta4")))
        np.testing.assert_allclose(s.beta, b, rtol=0.01)
        assert s.noise_var == pytest.approx(cal[s.name]["noise_var"]) and 0.8 < s.noise_var < 1.25
    assert not list(tmp_path.glob(".calibration.yaml.*"))          # no temp file left behind
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert pngs == [f"{n}_fit_error.png" for n in cfg.sensor_names]
    assert all((tmp_path / "plots" / p).stat().st_size > 10_000 for p in pngs)


def test_rrd_has_fig2_entities(cfg, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from psn_daemon.calibration.plots import log_fig2_rerun
    sweep, _ = make_sweep(cfg, "fig2", np.array([s.beta for s in cfg.sensors]), step=3.0)
    res = fit_sweep(sweep, cfg.object.radius)
    p = log_fig2_rerun(res, tmp_path / "cal.rrd", recording_id="pytest")
    store = RrdReader(str(p)).store()          # needs the footer: disconnect() wrote it
    ents = set(store.schema().entity_paths())
    for n in cfg.sensor_names:
        assert f"/calibration/{n}/error_vs_theta/calibrated" in ents
        assert f"/calibration/{n}/error_vs_d/below_distance" in ents
        assert f"/calibration/{n}/summary" in ents


def _bad(cfg, tmp_path: Path, u: np.ndarray, w: np.ndarray, y: np.ndarray) -> Path:
    p = tmp_path / "bad.csv"
    write_sweep_csv(sweep_from_arrays(["s1"], [u], [w], [y]), p)
    return p


def _run_bad(args: list[str], out: Path, capsys, match: str) -> None:
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2
    assert "error:" in err and match in err, err
    assert "Traceback" not in err
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*"))


@pytest.mark.parametrize("case", ["too_few", "no_angle", "no_distance"])
def test_cli_bad_sweeps_plain_error_and_no_file(cfg, tmp_path: Path, capsys, case: str) -> None:
    tm = TruthModel(TruthParams(kind="eq1"), TRUE_BETA[:1], cfg.object.radius)
    if case == "too_few":
        u, w = np.array([0.0, 5.0, 10.0, -5.0]), np.array([60.0, 80.0, 100.0, 120.0])
        match = "only 4 usable sweep points"
    elif case == "no_angle":
        u, w = np.zeros(200), np.linspace(40.0, 240.0, 200)
        match = "no angle spread"
    else:
        u, w = np.linspace(-30.0, 30.0, 200), np.full(200, 90.0)
        match = "no distance spread"
    y = tm.digitise(tm.response_uw(u, w, 1.0, sensor=0), np.random.default_rng(1))
    out = tmp_path / "cal.yaml"
    _run_bad(["calibrate", str(_bad(cfg, tmp_path, u, w, y)), "--config", str(PSN4), "--out", str(out)],
             out, capsys, match)


def test_cli_non_converging_fit_writes_nothing(cfg, tmp_path: Path, capsys) -> None:
    sweep = _write_sweep(cfg, tmp_path, step=3.0)
    out = tmp_path / "cal.yaml"
    _run_bad(["calibrate", str(sweep), "--config", str(PSN4), "--out", str(out), "--max-nfev", "1"],
             out, capsys, "did not converge")
    # An existing calibration is left untouched by a failed run.
    out.write_text("keep me\n")
    assert main(["calibrate", str(sweep), "--config", str(PSN4), "--out", str(out),
                 "--max-nfev", "1"]) == 2
    assert out.read_text() == "keep me\n"


def test_cli_malformed_csv_and_args(cfg, tmp_path: Path, capsys) -> None:
    p = tmp_path / "m.csv"
    p.write_text("sensor,u,w,signal\ns1,1,2,3\ns1,1,x,3\n")
    out = tmp_path / "cal.yaml"
    _run_bad(["calibrate", str(p), "--config", str(PSN4), "--out", str(out)], out, capsys,
             "m.csv:3: column 'w'")
    _run_bad(["calibrate", str(tmp_path / "absent.csv"), "--config", str(PSN4), "--out", str(out)],
             out, capsys, "cannot read sweep")
    _run_bad(["calibrate", "--config", str(PSN4), "--out", str(out)], out, capsys, "give a SWEEP")


def test_fit_rejects_all_zero_signal(cfg) -> None:
    u, w = paper_grid(3.0)
    sw = sweep_from_arrays(["s1"], [u], [w], [np.zeros(u.shape)])
    with pytest.raises(CalibrationError, match="positive signals"):
        fit_sweep(sw, cfg.object.radius)
