"""``psn-daemon estimate``: signals CSV in, estimates CSV out; malformed input named by line."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from psn_daemon.cli.main import main
from psn_daemon.config import STATE_NAMES, load_config
from psn_daemon.errors import InputError
from psn_daemon.estimation.ekf import Ekf
from psn_daemon.model.layouts import signals_for, trajectory
from psn_daemon.offline.estimate import estimate_csv
from psn_daemon.offline.signals_csv import ESTIMATE_COLUMNS, iter_signals

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "psn4.yaml"
CFG = load_config(CONFIG)
NAMES = CFG.sensor_names


def _write_signals(path: Path, n: int = 300, *, holes: bool = True) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.0008, 0.0012, n))
    t[150:] += 0.004                                   # a few dropped frames
    x = trajectory(t)
    y = signals_for(CFG, x, rng=rng)
    if holes:
        y[rng.random(y.shape) < 0.1] = np.nan
    # Columns shuffled: the reader maps them by name.
    order = [2, 0, 3, 1]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", *(NAMES[i] for i in order)])
        for k in range(n):
            w.writerow([repr(float(t[k])),
                        *("" if math.isnan(y[k, i]) else repr(float(y[k, i])) for i in order)])
    return t, y


def _read(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def test_estimate_cli_writes_the_documented_columns_and_tracks_the_object(tmp_path: Path,
                                                                          capsys) -> None:
    inp, out = tmp_path / "signals.csv", tmp_path / "est.csv"
    t, _ = _write_signals(inp)
    assert main(["estimate", "--config", str(CONFIG), "--input", str(inp),
                 "--output", str(out)]) == 0
    assert "300 estimates written" in capsys.readouterr().err
    header, data = _read(out)
    assert header == ["t", *STATE_NAMES, *(f"var_{n}" for n in STATE_NAMES), "nis", "n_used"]
    assert tuple(header) == ESTIMATE_COLUMNS
    assert data.shape == (300, 13)
    assert np.array_equal(data[:, 0], t)                 # exact round trip of the times
    truth = trajectory(t)
    assert np.abs(data[-50:, 0 + 1] - truth[-50:, 0]).max() < 1.0      # q1 within 1 mm
    assert np.abs(data[-50:, 3] - truth[-50:, 2]).max() < 2.0          # q2 within 2 mm
    assert (data[:, 6:11] > 0).all()
    assert ((data[:, 12] >= 0) & (data[:, 12] <= 4)).all() and (data[:, 12] < 4).any()


def test_output_is_exactly_the_reference_filter(tmp_path: Path) -> None:
    inp, out = tmp_path / "signals.csv", tmp_path / "est.csv"
    t, y = _write_signals(inp)
    estimate_csv(CFG, inp, out)
    _, data = _read(out)
    ref = Ekf(CFG)
    for k in range(len(t)):
        r = ref.step(float(t[k]), y[k])
        assert np.allclose(data[k, 1:6], r.x, rtol=1e-9, atol=1e-9)
        assert np.allclose(data[k, 6:11], np.diag(r.P), rtol=1e-9, atol=1e-12)
        assert data[k, 12] == r.n_used
        assert (math.isnan(data[k, 11]) and math.isnan(r.nis)) or math.isclose(
            data[k, 11], r.nis, rel_tol=1e-8, abs_tol=1e-9)


def test_empty_cells_are_missing_samples(tmp_path: Path) -> None:
    p = tmp_path / "s.csv"
    p.write_text("t,s1,s2,s3,s4\n0.0,1,,3,4\n0.001, , , , \n\n")
    rows = list(iter_signals(p, NAMES))
    assert [r[0] for r in rows] == [2, 3]
    assert np.isnan(rows[0][2][1]) and rows[0][2][0] == 1.0
    assert np.isnan(rows[1][2]).all()


def test_bom_spaces_and_column_order_are_accepted(tmp_path: Path) -> None:
    p = tmp_path / "s.csv"
    p.write_bytes("\ufeff s4 , t ,s1,s2,s3\r\n 4.0 , 0.5 ,1,2,3\r\n".encode())
    ((line, t, y),) = list(iter_signals(p, NAMES))
    assert line == 2 and t == 0.5 and y.tolist() == [1.0, 2.0, 3.0, 4.0]


HEADER = "t,s1,s2,s3,s4\n"
OK_ROW = "0.0,1,2,3,4\n"


@pytest.mark.parametrize(("text", "line", "match"), [
    ("", None, "empty file"),
    ("t,s1,s2,s3\n" + OK_ROW, 1, "missing column 's4'"),
    ("s1,s2,s3,s4\n", 1, "missing column 't'"),
    ("t,s1,s2,s3,s4,s5\n", 1, "unknown column 's5'"),
    ("t,s1,s2,s3,s4,s1\n", 1, "duplicate column 's1'"),
    ("t,s1,s2,s3,s4,t\n", 1, "duplicate column 't'"),
    (HEADER + OK_ROW + "0.001,1,2,x3,4\n", 3, "column 's3': not a number: 'x3'"),
    (HEADER + OK_ROW + "0.001,1,2,3\n", 3, "expected 5 cells, got 4"),
    (HEADER + OK_ROW + "0.001,1,2,3,4,5\n", 3, "expected 5 cells, got 6"),
    (HEADER + "0.002,1,2,3,4\n" + OK_ROW, 3, "time goes backwards"),
    (HEADER + OK_ROW + ",1,2,3,4\n", 3, "column 't': empty cell"),
    (HEADER + OK_ROW + "0.001,1,nan,3,4\n", 3, "leave the cell empty"),
    (HEADER + OK_ROW + "0.001,1,2,inf,4\n", 3, "not a finite number"),
    (HEADER + "abc,1,2,3,4\n", 2, "column 't': not a number"),
    (HEADER + OK_ROW + '0.001,"1,2,3,4\n', 3, "expected 5 cells"),
])
def test_malformed_input_names_the_line_and_writes_nothing(tmp_path: Path, text: str,
                                                           line: int | None, match: str,
                                                           capsys) -> None:
    inp, out = tmp_path / "bad.csv", tmp_path / "est.csv"
    inp.write_text(text)
    out.write_text("previous results\n")
    with pytest.raises(InputError, match=match) as ei:
        estimate_csv(CFG, inp, out)
    msg = str(ei.value)
    assert str(inp) in msg
    if line is not None:
        assert f"line {line}:" in msg
    assert out.read_text() == "previous results\n"           # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv", "est.csv"]   # no temp
    # The CLI prints the same message, no traceback, exit 2.
    rc = main(["estimate", "-c", str(CONFIG), "-i", str(inp), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and match in err and "Traceback" not in err


def test_unreadable_input_and_unwritable_output(tmp_path: Path, capsys) -> None:
    with pytest.raises(InputError, match="cannot read"):
        estimate_csv(CFG, tmp_path / "nope.csv", tmp_path / "o.csv")
    inp = tmp_path / "s.csv"
    inp.write_bytes(b"t,s1,s2,s3,s4\n0.0,1,2,3,\xff\n")
    with pytest.raises(InputError, match="not UTF-8"):
        estimate_csv(CFG, inp, tmp_path / "o.csv")
    inp.write_text(HEADER + OK_ROW)
    rc = main(["estimate", "-c", str(CONFIG), "-i", str(inp), "-o",
               str(tmp_path / "no" / "such" / "dir.csv")])
    assert rc == 2 and "cannot write" in capsys.readouterr().err


def test_bad_config_is_reported_by_the_cli(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.read_text().replace("radius: 32.75", "radius: 0.03275"))
    inp = tmp_path / "s.csv"
    inp.write_text(HEADER + OK_ROW)
    rc = main(["estimate", "-c", str(cfg), "-i", str(inp), "-o", str(tmp_path / "o.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "object.radius" in err and "metres" in err
    assert not (tmp_path / "o.csv").exists()
