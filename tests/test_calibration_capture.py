"""Calibration capture through the daemon's board link (issue 7): the simulated board's
calibration-sweep scenario stands in for the positioner; SIM_TRUTH gives the positions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from psn_daemon.calibration.capture import CaptureSink, align
from psn_daemon.calibration.sweep import read_sweep_csv
from psn_daemon.cli.main import main
from psn_daemon.config import load_config
from psn_daemon.config.loader import load_calibration
from psn_daemon.errors import CalibrationError

ROOT = Path(__file__).resolve().parent.parent
PSN4 = ROOT / "config" / "psn4.yaml"
SWEEP = ROOT / "config" / "examples" / "calibration_sweep_coarse.yaml"


@pytest.fixture(scope="module")
def captured(tmp_path_factory) -> tuple[Path, Path, str]:
    tmp = tmp_path_factory.mktemp("capture")
    out, csv = tmp / "cal.yaml", tmp / "sweep.csv"
    rc = main(["calibrate", "--capture", "--sim", str(SWEEP), "--config", str(PSN4),
               "--out", str(out), "--capture-to", str(csv)])
    assert rc == 0
    return out, csv, str(tmp)


def test_capture_positions_are_the_grid_in_the_swept_sensors_frame(captured) -> None:
    _, csv, _ = captured
    cfg = load_config(PSN4)
    s2 = read_sweep_csv(csv, cfg)["s2"]
    # The scenario steps the centre on a 3 mm grid in s2's frame: u = -45 + 3 i, w = 36 + 3 j.
    np.testing.assert_allclose((s2.u + 45.0) / 3.0, np.round((s2.u + 45.0) / 3.0), atol=1e-6)
    np.testing.assert_allclose((s2.w - 36.0) / 3.0, np.round((s2.w - 36.0) / 3.0), atol=1e-6)
    assert s2.u.min() == pytest.approx(-45.0) and s2.u.max() == pytest.approx(45.0)
    assert s2.w.min() == pytest.approx(36.0) and s2.w.max() == pytest.approx(249.0)
    pts = {(round(u), round(w)) for u, w in zip(s2.u, s2.w, strict=True)}
    assert len(pts) > 0.99 * 31 * 72          # every grid point but possibly the last
    # Another sensor sees the same centres through its own ^Si T_G.
    s3 = read_sweep_csv(csv, cfg)["s3"]
    assert not np.allclose(s3.u, s2.u)


def test_capture_calibration_fits_the_boards_sensor(captured) -> None:
    out, _, _ = captured
    cal = load_calibration(out)
    true = load_config(PSN4).sensors[1].beta        # the simulated board's s2 (fig2 truth)
    b = cal["s2"]
    # Fig. 2-like truth: eq. (1) absorbs its smooth errors, so only close to the truth's betas.
    assert b["beta1"] == pytest.approx(true[0], rel=0.1)
    assert b["beta2"] == pytest.approx(true[1], rel=0.05)
    assert b["beta3"] == pytest.approx(true[2], rel=0.1)
    assert b["beta4"] == pytest.approx(true[3], abs=1.5)
    # Board noise plus the truth's smooth bias: a few mV rms, not the tens of a wrong model.
    assert 1.0 < b["noise_var"] < 30.0


def test_capture_csv_refits_to_the_same_calibration(captured, tmp_path: Path) -> None:
    out, csv, _ = captured
    again = tmp_path / "again.yaml"
    assert main(["calibrate", str(csv), "--config", str(PSN4), "--out", str(again)]) == 0
    a, b = load_calibration(out), load_calibration(again)
    for name in a:
        for k in ("beta1", "beta2", "beta3", "beta4"):
            assert b[name][k] == pytest.approx(a[name][k], rel=1e-4, abs=1e-6)


def test_capture_of_a_scenario_without_sweep_is_a_plain_error(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cal.yaml"
    rc = main(["calibrate", "--capture", "--sim", str(ROOT / "config/scenarios/paper_4_1_stationary.yaml"),
               "--config", str(PSN4), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "not a calibration-sweep scenario" in err and "Traceback" not in err
    assert not out.exists()


def test_align_keeps_only_unambiguous_samples() -> None:
    cfg = load_config(PSN4)
    sink = CaptureSink()
    # Positioner at A for frames 0..4, then B for 5..9; one SIM_TRUTH per frame.
    for k in range(10):
        t = 1000 * k
        q = (0.0, 60.0) if k < 5 else (3.0, 60.0)
        sink.on_truth(t, np.array([q[0], 0.0, q[1], 0.0, 1.0]))

        class _E:  # the two fields CaptureSink reads
            t_board_us = t
            flags = 0

        class _D:
            signal = np.full(4, float(k))

        sink.on_estimate(_E(), _D())  # type: ignore[arg-type]
    sweep, st = align(sink, cfg, settle_frames=1)
    # Frames 0 and 9 lack a neighbour; 4 and 5 straddle the move.
    assert st.n_kept == 6 and st.n_ambiguous == 4
    np.testing.assert_array_equal(sweep["s1"].signal, [1, 2, 3, 6, 7, 8])
    # Settling: skip 2 frames after each move (and the first frames, whose history is unknown).
    sweep, st = align(sink, cfg, settle_frames=2)
    np.testing.assert_array_equal(sweep["s1"].signal, [2, 3, 7, 8])
    with pytest.raises(CalibrationError, match="SIM_TRUTH"):
        align(CaptureSink(), cfg)
