"""``psn-daemon estimate``: signals CSV in, estimates CSV out; malformed input named by line."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from psn_daemon.cli.main import main
from psn_daemon.config import STATE_NAMES, load_config, loads_config
from psn_daemon.errors import InputError
from psn_daemon.estimation.bank import make_supervisor, recognise
from psn_daemon.estimation.ekf import Ekf
from psn_daemon.estimation.supervisor import Supervisor
from psn_daemon.messages import TrackState
from psn_daemon.model.layouts import fan_config, signals_for, synthetic_signals, trajectory
from psn_daemon.offline import estimate as estimate_mod
from psn_daemon.offline import signals_csv
from psn_daemon.offline.estimate import estimate_csv
from psn_daemon.offline.rows_writer import ChildRowWriter
from psn_daemon.offline.signals_csv import (
    ESTIMATE_COLUMNS,
    EstimateWriter,
    iter_signal_blocks,
    iter_signals,
)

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
    assert header == ["t", *STATE_NAMES, *(f"var_{n}" for n in STATE_NAMES), "nis", "n_used",
                      "track", "track_age_s", "object_class", "object_p", "size", "size_sigma"]
    assert tuple(header) == ESTIMATE_COLUMNS
    assert data.shape == (300, 19)
    assert np.array_equal(data[:, 0], t)                 # exact round trip of the times
    track, age = data[:, 13], data[:, 14]
    assert set(track.tolist()) <= {int(s) for s in TrackState}
    assert (track[-200:] == TrackState.TRACKING).all()  # locked within the first 0.1 s
    truth = trajectory(t)
    assert np.abs(data[-50:, 0 + 1] - truth[-50:, 0]).max() < 1.0      # q1 within 1 mm
    assert np.abs(data[-50:, 3] - truth[-50:, 2]).max() < 2.0          # q2 within 2 mm
    no_obj = track == TrackState.NO_OBJECT
    assert np.isnan(data[no_obj, 1:12]).all() and (data[no_obj, 12] == 0).all()
    assert (data[~no_obj, 6:11] > 0).all()
    assert ((data[:, 12] >= 0) & (data[:, 12] <= 4)).all() and (data[:, 12] < 4).any()
    # the age counts board time since the last transition (a new search while ACQUIRING is
    # one too): 0 at a change of state, else the previous row's plus the step
    same = np.flatnonzero(track[1:] == track[:-1]) + 1
    grows = np.abs(age[same] - age[same - 1] - (t[same] - t[same - 1])) < 1e-12
    assert (grows | (age[same] == 0.0)).all() and grows.mean() > 0.95
    assert (age[np.flatnonzero(track[1:] != track[:-1]) + 1] == 0.0).all()
    # the pinned cylinder of the config: CYLINDER of its radius while TRACKING, else UNKNOWN
    on = track == TrackState.TRACKING
    assert (data[on, 15] == 1).all() and (data[~on, 15] == 0).all()
    assert (data[on, 16] == 1.0).all() and (data[on, 17] == 32.75).all()
    assert (data[on, 18] == 0.0).all() and np.isnan(data[~on, 17]).all()


def _write_messy(path: Path, n: int = 3000) -> None:
    """A signals CSV with every kind of trouble a file can have and still be valid: shuffled
    columns, a BOM, CRLF line ends, spaces and tabs around cells, empty and blank cells, blank
    lines and rows of blank cells, repeated times, gaps beyond max_gap_s (re-initialisation),
    stretches of saturated, dark and negative signals (out of model), a huge outlier."""
    rng = np.random.default_rng(15)
    t = np.cumsum(rng.uniform(0.0005, 0.0015, n))
    t[700:] += 0.8                                     # > max_gap_s: re-initialisation
    t[2200:] += 3.0
    t[1000:1006] = t[1000]                             # tau = 0
    y = signals_for(CFG, trajectory(t), rng=rng)
    y[rng.random(y.shape) < 0.15] = np.nan
    y[400:420] = np.nan                                # rows without any sample
    y[1300:1330] = 4999.75                             # saturated
    y[1330:1500, :2] = 0.0                             # dark left pair
    y[1600:1604] = -50.0
    y[1800, 1] = 1e300
    order = [2, 0, 3, 1]
    lines = [" , ".join(["t", *(NAMES[i] for i in order)])]
    for k in range(n):
        cells = [repr(float(t[k])), *("" if math.isnan(y[k, i]) else repr(float(y[k, i]))
                                      for i in order)]
        if k % 7 == 3:
            cells = [f" {c}\t" if c else " " for c in cells]
        lines.append(",".join(cells))
        if k % 250 == 11:
            lines += ["", " , ,\t, , "]
    path.write_bytes(("\ufeff" + "\r\n".join(lines) + "\r\n").encode())


def _rows_read_by_the_row_reader(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = list(iter_signals(path, NAMES))
    return np.array([r[1] for r in rows]), np.array([r[2] for r in rows])


def _the_same_floats(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit for bit (NaN in the same places, -0.0 apart from 0.0)."""
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_bulk_reader_reads_a_messy_file_as_the_row_reader_does(tmp_path: Path,
                                                                monkeypatch) -> None:
    inp = tmp_path / "messy.csv"
    _write_messy(inp)
    t, y = _rows_read_by_the_row_reader(inp)
    assert len(t) == 3000 and np.isnan(y).any()

    def no_row_reader(*args: object, **kw: object) -> None:
        raise AssertionError("the bulk reader handed a plain block to the row reader")

    monkeypatch.setattr(signals_csv, "_rows", no_row_reader)
    for block_bytes in (4096, 1 << 20):               # many blocks, and one
        blocks = list(iter_signal_blocks(inp, NAMES, block_bytes))
        assert len(blocks) > 1 or block_bytes > inp.stat().st_size
        assert _the_same_floats(np.concatenate([b.t for b in blocks]), t)
        assert _the_same_floats(np.concatenate([b.y for b in blocks]), y)
        assert blocks[-1].bytes_read == inp.stat().st_size


_CELL = st.one_of(
    st.text(alphabet="0123456789eE+-. \t", max_size=7),
    st.sampled_from(["", " ", "1e400", "-1e400", "nan", "inf", "1_0", "0x1", '"7"', "\u0661", "5\r",
                     "1.5", "-0.0", "+.5e-3", "1.", "e5", "1e", "--1"]),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(st.lists(_CELL, min_size=4, max_size=6), max_size=12),
       times=st.lists(st.floats(0.0, 1.0), min_size=12, max_size=12),
       block_bytes=st.sampled_from([1, 16, 64, 1 << 20]), crlf=st.booleans(),
       ordered=st.booleans())
def test_bulk_and_row_readers_accept_the_same_cells_as_the_same_floats(
        tmp_path: Path, rows: list[list[str]], times: list[float], block_bytes: int,
        crlf: bool, ordered: bool) -> None:
    """Whatever the cells hold, both readers give the same rows bit for bit, or the same
    error (file, line and wording)."""
    if ordered:
        times.sort()
    lines = ["s2,t,s1,s3,s4"]
    for k, cells in enumerate(rows):
        lines.append(",".join([cells[0], repr(times[k]), *cells[1:]]))  # usually 5 cells
    inp = tmp_path / "cells.csv"
    inp.write_bytes((("\r\n" if crlf else "\n").join(lines) + "\n").encode())

    def read(f: object) -> tuple[str, object]:
        try:
            return "ok", f()
        except InputError as exc:
            return "error", str(exc)

    ref = read(lambda: _rows_read_by_the_row_reader(inp))
    got = read(lambda: list(iter_signal_blocks(inp, NAMES, block_bytes)))
    assert ref[0] == got[0], (ref, got)
    if ref[0] == "error":
        assert ref[1] == got[1]
        return
    t, y = ref[1]
    blocks = got[1]
    t2 = np.concatenate([b.t for b in blocks]) if blocks else np.empty(0)
    y2 = np.concatenate([b.y for b in blocks]) if blocks else np.empty((0, 4))
    assert _the_same_floats(t2, t.reshape(-1)) and _the_same_floats(y2, y.reshape(-1, 4))


def _estimates_of_the_step_path(cfg, inp: Path, out: Path) -> None:
    """The estimates CSV as the daemon's step path gives it, row by row: Supervisor.step on the
    row reader's rows (restarted at a gap beyond max_gap_s, as the daemon is), each written by
    EstimateWriter.write."""
    sup = make_supervisor(cfg)
    t_prev = None
    with EstimateWriter(out) as w:
        for _line, t, y in iter_signals(inp, cfg.sensor_names):
            if t_prev is not None and t - t_prev > cfg.filter.max_gap_s:
                sup.restart(t, "gap")
            t_prev = t
            state = sup.step(t, y)
            x, P, rec = recognise(sup)
            trk = sup.track
            nis, n_used = (math.nan, 0) if trk is None else (trk.out.nis, trk.out.n_used)
            w.write(t, x, np.diag(P), nis, n_used, state, sup.time_in_state(),
                    (int(rec.cls), rec.probability, rec.size, rec.size_sigma))


@pytest.mark.parametrize("child", [False, True])
@pytest.mark.parametrize("variant", ["psn4", "plain", "gate", "bank"])
def test_estimate_writes_the_step_paths_estimates_byte_for_byte(tmp_path: Path, child: bool,
                                                                 variant: str) -> None:
    text = CONFIG.read_text()
    text = {"psn4": text, "plain": text.replace("iterations: 5", "iterations: 1"),
            "gate": text.replace("gate_mahalanobis2: null", "gate_mahalanobis2: 16.0"),
            "bank": text}[variant]
    cfg = loads_config(text, source=variant, base_dir=CONFIG.parent)
    if variant == "bank":       # recognition: a cylinder of unknown radius or a flat surface
        cfg = dataclasses.replace(cfg, object=dataclasses.replace(
            cfg.object, model="cylinder_radius", radius=45.0,
            candidates=("cylinder_radius", "plane")))
    inp = tmp_path / "messy.csv"
    _write_messy(inp)
    estimate_csv(cfg, inp, tmp_path / "bulk.csv", child=child)
    _estimates_of_the_step_path(cfg, inp, tmp_path / "rows.csv")
    assert (tmp_path / "bulk.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()


def test_estimate_writes_the_vector_paths_estimates_byte_for_byte(tmp_path: Path) -> None:
    cfg = fan_config(64)
    t, y, _ = synthetic_signals(cfg, 600, seed=3)
    y[np.random.default_rng(2).random(y.shape) < 0.1] = np.nan
    inp = tmp_path / "fan.csv"
    with inp.open("w") as fh:
        fh.write(",".join(["t", *cfg.sensor_names]) + "\n")
        for k in range(len(t)):
            fh.write(",".join([repr(float(t[k])), *("" if math.isnan(v) else repr(float(v))
                                                    for v in y[k])]) + "\n")
    s = estimate_csv(cfg, inp, tmp_path / "bulk.csv", child=True)
    _estimates_of_the_step_path(cfg, inp, tmp_path / "rows.csv")
    assert s.rows == 600
    assert (tmp_path / "bulk.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()


#: One step of the reference filter from the same prior as the fast one: they round
#: differently (operation order, numpy's kernels), by up to ~1e-11 of each quantity's scale
#: at the worst-conditioned steps of these files (acquisition from the wide P0); a different
#: model (Q, R, h, H, an update's decisions) moves the step by orders of magnitude more.
STEP_RTOL = 1e-8


def test_estimates_are_the_supervisors_and_its_tracks_steps_the_reference_filters(
        tmp_path: Path) -> None:
    """Each row is the supervisor's, stepped row by row, bit for bit; and at each TRACKING row
    the track's step is what the reference Ekf computes from the same prior (the track's
    posterior of the row before), so rounding cannot compound over the run."""
    inp, out = tmp_path / "messy.csv", tmp_path / "est.csv"
    _write_messy(inp)
    s = estimate_csv(CFG, inp, out)
    _, data = _read(out)
    sup, ref = Supervisor(CFG), Ekf(CFG)
    t_prev = None
    compared = 0
    states = []
    for k, (_line, t, y) in enumerate(iter_signals(inp, NAMES)):
        if t_prev is not None and t - t_prev > CFG.filter.max_gap_s:
            sup.restart(t, "gap")
        t_prev = t
        before = sup.track if sup.state == TrackState.TRACKING else None
        prior = None if before is None else (before.ekf.x, before.ekf.P, before.ekf.t)
        fades = sup.fades
        state = sup.step(t, y)
        states.append(state)
        x, P = sup.published()
        assert data[k, 13] == state and data[k, 14] == sup.time_in_state(), k
        assert data[k, 1:6].tobytes() == x.tobytes(), k                  # NaN in place too
        assert data[k, 6:11].tobytes() == np.diag(P).tobytes(), k
        if (state != TrackState.TRACKING or sup.track is not before or prior is None
                or sup.fades != fades):    # a faded step's P was widened after the filter's
            continue
        so = before.out
        ref.reset(x0=prior[0], P0=prior[1])
        ref.t = prior[2]
        r = ref.step(t, np.where(sup.stuck, np.nan, y))
        sig = np.sqrt(np.diag(r.P_prior))
        assert np.array_equal(data[k, 1:6], so.x) and data[k, 12] == so.n_used == r.n_used, k
        assert np.all(np.abs(so.x - r.x) <= STEP_RTOL * (np.abs(r.x) + sig)), k
        assert np.all(np.abs(np.diag(so.P) - np.diag(r.P)) <= STEP_RTOL * sig**2), k
        if math.isnan(r.nis):
            assert math.isnan(data[k, 11]), k
        else:
            assert abs(data[k, 11] - r.nis) <= STEP_RTOL * (r.nis + r.n_used), k
        compared += 1
    assert compared > 2000 and s.tracking_rows == states.count(TrackState.TRACKING)
    assert s.n_resets == 2 and s.acquisitions >= 3                    # the start and two gaps
    assert s.n_out_of_model > 0 and s.no_update_rows > 0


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


def test_a_bad_row_after_many_blocks_writes_nothing_and_stops_the_formatting_child(
        tmp_path: Path, monkeypatch) -> None:
    inp, out = tmp_path / "signals.csv", tmp_path / "est.csv"
    _write_signals(inp, 2000, holes=True)
    with inp.open("a") as fh:
        fh.write("99.0,1,2,3,x\n")
    out.write_text("previous results\n")
    monkeypatch.setattr(signals_csv, "BLOCK_BYTES", 4096)
    with pytest.raises(InputError, match=r"line 2002: column 's2': not a number: 'x'"):
        estimate_csv(CFG, inp, out, child=True)
    assert out.read_text() == "previous results\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["est.csv", "signals.csv"]


def test_a_failing_formatting_child_is_an_oserror_and_leaves_no_output(tmp_path: Path,
                                                                       monkeypatch) -> None:
    bad = str(tmp_path / "no" / "such" / "dir.csv")
    w = ChildRowWriter(bad, len(ESTIMATE_COLUMNS))
    w.put([0.0] * len(ESTIMATE_COLUMNS))
    with pytest.raises(OSError, match="CSV writer process failed: No such file or directory"):
        w.close()
    # In a run: the child fails at its first write; the run stops with its message.
    inp, out = tmp_path / "signals.csv", tmp_path / "est.csv"
    _write_signals(inp, 2000)
    out.write_text("previous results\n")
    monkeypatch.setattr(signals_csv, "BLOCK_BYTES", 4096)
    monkeypatch.setattr(signals_csv, "ChildRowWriter",
                        lambda _path, n, ints: ChildRowWriter(bad, n, ints))
    with pytest.raises(OSError, match="No such file or directory"):
        estimate_csv(CFG, inp, out, child=True)
    assert out.read_text() == "previous results\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["est.csv", "signals.csv"]


def test_progress_counts_the_whole_input(tmp_path: Path, monkeypatch) -> None:
    inp = tmp_path / "signals.csv"
    _write_signals(inp, 2000)
    seen: dict[str, float] = {"done": 0.0}

    class Bar:
        def __init__(self, total: float | None, **kw: object) -> None:
            seen["total"] = total
            seen.update(kw)

        def update(self, n: float = 1) -> None:
            seen["done"] += n

        def __enter__(self) -> Bar:
            return self

        def __exit__(self, *exc: object) -> None:
            pass

    monkeypatch.setattr(signals_csv, "BLOCK_BYTES", 4096)
    monkeypatch.setattr(estimate_mod, "progress", Bar)
    estimate_csv(CFG, inp, tmp_path / "est.csv", quiet=True)
    assert seen["total"] == seen["done"] == inp.stat().st_size
    assert seen["quiet"] is True and seen["desc"] == "estimate"


def test_an_object_that_leaves_is_lost_then_gone_with_the_documented_cells(tmp_path: Path) -> None:
    """The object sits in front for 1.5 s, then is far out of range (the sensors see noise):
    TRACKING, then LOST (within 50 ms) with the last lock frozen in every row, then NO_OBJECT
    with NaN cells."""
    rng = np.random.default_rng(8)
    t = np.cumsum(rng.uniform(0.0009, 0.0011, 3000))
    x = trajectory(t)
    left = t > 1.5
    x[left, 2] = 2000.0
    y = signals_for(CFG, x, rng=rng)
    inp, out = tmp_path / "leave.csv", tmp_path / "est.csv"
    with inp.open("w") as fh:
        fh.write(",".join(["t", *NAMES]) + "\n")
        fh.writelines(",".join(map(repr, r)) + "\n" for r in np.column_stack((t, y)).tolist())
    estimate_csv(CFG, inp, out)
    text = out.read_text().splitlines()
    _, data = _read(out)
    track = data[:, 13]
    assert (track[(t > 0.5) & ~left] == TrackState.TRACKING).all()
    assert not (track[t > 1.55] == TrackState.TRACKING).any()      # within 50 ms
    lost = np.flatnonzero(track == TrackState.LOST)
    gone = np.flatnonzero(left & (track == TrackState.NO_OBJECT))
    assert len(lost) and len(gone) and lost[0] < gone[0] and t[lost[0]] - 1.5 < 0.05
    frozen = data[lost, 1:11]
    assert np.isfinite(frozen).all() and (frozen == frozen[0]).all()
    assert np.isnan(data[gone, 1:12]).all() and (data[gone, 12] == 0).all()
    # a NaN cell reads "nan"; finite ones keep their repr
    cells = text[1 + gone[0]].split(",")
    assert cells[1:12] == ["nan"] * 11 and cells[13] == "0"
    assert text[1 + lost[0]].split(",")[1] == repr(float(data[lost[0], 1]))


def test_published_diag_is_published_bit_for_bit_in_every_state() -> None:
    """The offline row's numbers (Supervisor.published_diag) are published()'s x and diag(P),
    bit for bit, through an acquisition, a track, a loss (the frozen lock) and no object."""
    rng = np.random.default_rng(21)
    t = np.cumsum(rng.uniform(0.0009, 0.0011, 2500))
    x = trajectory(t)
    x[t > 1.2, 2] = 2000.0                                 # leaves: LOST, then NO_OBJECT
    y = signals_for(CFG, x, rng=rng)
    y[rng.random(y.shape) < 0.05] = np.nan
    sup = Supervisor(CFG, use_x0=False)
    seen = set()
    for tk, yk in zip(t.tolist(), y, strict=True):
        seen.add(sup.step(tk, yk))
        xp, P = sup.published()
        row = np.array(sup.published_diag())
        assert row.tobytes() == np.concatenate([xp, np.diag(P)]).tobytes(), (tk, sup.state)
    assert seen == set(TrackState)
