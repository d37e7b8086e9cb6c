"""The end-to-end benchmark's catch-up measurement (``tools/bench_e2e.py --catchup``): the drain
rate after a stall is what the client really received, from the end of the stall until the lag
is back to what it was before it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("bench_e2e", ROOT / "tools" / "bench_e2e.py")
assert _spec is not None and _spec.loader is not None
bench = sys.modules.get("bench_e2e") or importlib.util.module_from_spec(_spec)
if "bench_e2e" not in sys.modules:
    sys.modules["bench_e2e"] = bench
    _spec.loader.exec_module(bench)


def rows(t_recv_ns: np.ndarray, t_board_us: np.ndarray) -> np.ndarray:
    n = len(t_recv_ns)
    return np.stack([np.arange(n), t_recv_ns, t_recv_ns, t_recv_ns, t_board_us], axis=1
                    ).astype(np.int64)


def test_catchup_is_the_drain_rate_until_the_lag_is_back() -> None:
    # 1 kHz board; the client sees each estimate 300 µs after its board time, until a 2 s stall
    # at t = 3 s: then the 2000 held estimates and the new ones arrive at 5000/s until caught up.
    rate, drain = 1000, 5000.0
    t_board = np.arange(0, 8000) * 1000                        # µs
    t_recv = t_board * 1000 + 300_000                          # ns
    stop, cont = 3_000_000_000, 5_000_000_000
    held = (t_recv >= stop) & (t_recv < cont)
    late = np.flatnonzero(t_recv >= stop)
    # received back to back from `cont` at the drain rate, until that overtakes real time
    drained = cont + (np.arange(len(late)) * 1e9 / drain).astype(np.int64)
    t_new = np.maximum(drained, t_recv[late])
    t_recv = t_recv.copy()
    t_recv[late] = t_new
    hz, n, dt = bench.catchup(rows(t_recv, t_board), stop, cont, rate)
    # caught up after T with drain*T = 2000 + rate*T: T = 0.5 s, 2500 estimates
    assert abs(dt - 0.5) < 0.01 and abs(n - 2500) <= 10 and abs(hz - drain) < 50
    assert held.sum() == 2000
    res = bench.Result(label="x", sensors=4, rate_hz=rate, window_s=1.0, written=1, received=1,
                       dropped=0, board_dropped_tx=0, lat_med_us=1.0, lat_p99_us=1.0,
                       base_med_us=1.0, base_p99_us=1.0, added_med_us=1.0, read_med_us=1.0,
                       proc_med_us=1.0, inproc_med_us=1.0, inproc_p99_us=1.0, cpu=0.1,
                       loop_p50_us=None, loop_p99_us=None, stall_s=2.0, catchup_hz=hz,
                       catchup_n=n, catchup_s=dt)
    assert "5.00x the board's 1000 Hz (target >= 3x: ok)" in res.lines()[-1]


def test_a_daemon_that_never_catches_up_reports_no_rate() -> None:
    t_board = np.arange(0, 5000) * 1000
    t_recv = t_board * 1000 + 300_000
    t_recv[3000:] += 2_000_000_000                             # lag stays 2 s behind
    hz, n, _ = bench.catchup(rows(t_recv, t_board), 3_000_000_000, 5_000_000_000, 1000)
    assert np.isnan(hz) and n == 0
