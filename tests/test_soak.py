"""The soak: ``tools/soak.py`` for two minutes (a fault every 20 s, all five kinds), its
judgement of a run, and the simulated board's timed faults it schedules (corruption bursts,
line garbage)."""

from __future__ import annotations

import importlib.util
import itertools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from test_sim_board import Host, make_scenario
from test_sim_board_faults import _start, _wait_idle

from psn_daemon.sim.board import SimBoard
from psn_daemon.sim.faults import CorruptFault, GarbageFault

ROOT = Path(__file__).resolve().parent.parent
SOAK = ROOT / "tools" / "soak.py"

_spec = importlib.util.spec_from_file_location("soak", SOAK)
assert _spec is not None and _spec.loader is not None
soak = importlib.util.module_from_spec(_spec)
sys.modules["soak"] = soak
_spec.loader.exec_module(soak)


# -- the simulated board's timed faults -----------------------------------------------------------

def test_corrupt_bursts_and_timed_garbage_parse_and_show_on_the_wire() -> None:
    sc = make_scenario(3.0, extra=(
        "faults:\n"
        "  corrupt:\n"
        "    - {byte_rate: 2.0e-3, from_s: 0.5, until_s: 0.8}\n"
        "    - {byte_rate: 2.0e-3, from_s: 2.0, until_s: 2.3}\n"
        "  garbage:\n"
        "    - {at_s: 1.5, bytes: 300}\n"))
    f = sc.sections["faults"]
    assert [c.window.from_s for c in f.corrupt] == [0.5, 2.0]
    assert isinstance(f.corrupt[0], CorruptFault)
    assert f.garbage == (GarbageFault(1.5, 300),)
    with SimBoard(sc, fast=True) as board:
        host = Host(board.port)
        _start(host)
        _wait_idle(host)
        host.close()
        stats = board.stats()
    assert stats["fault_garbage_bytes"] == 300
    assert stats["fault_bytes_corrupted"] > 10
    d = host.dec.stats
    assert d.crc_errors + d.cobs_errors + d.truncated > 5
    assert d.garbage_bytes > 0 or d.cobs_errors + d.crc_errors > 0
    # a burst costs the frames it hits; outside the bursts and the garbage every sample arrives
    ts = [m.t_us for m in host.samples()]
    assert 3000 - 200 < len(ts) < 3000
    windows = ((0.45, 0.85), (1.45, 1.6), (1.95, 2.35))  # s after the first sample
    gaps = [(a - ts[0]) * 1e-6 for a, b in itertools.pairwise(ts) if b - a != 1000]
    assert gaps and all(any(lo <= g <= hi for lo, hi in windows) for g in gaps), gaps


def test_a_single_corrupt_mapping_is_still_one_window() -> None:
    f = make_scenario(1.0, extra="faults: {corrupt: {byte_rate: 1.0e-4, until_s: 0.5}}\n"
                      ).sections["faults"]
    assert len(f.corrupt) == 1 and f.corrupt[0].window.until_s == 0.5


# -- the soak's judgement -------------------------------------------------------------------------

class FakeRx:
    def __init__(self, gaps: list[tuple[float, int]], changes: list[tuple[float, str]]) -> None:
        self.t_first = 100.0
        self.health_changes = [(100.0, "OK"), *changes]
        self.sample_gaps = gaps
        self.index_gaps: list[tuple[float, int]] = []
        self.n = 1000
        self.v1 = False
        self.format_errors = 0


def samples(rss: list[float], fds: int = 10, threads: int = 4) -> list[dict[str, Any]]:
    return [{"t_s": 20.0 * (i + 1), "rss_mb": r, "fds": fds, "threads": threads, "health": "OK",
             "received": 0} for i, r in enumerate(rss)]


def test_analyse_passes_a_clean_run_and_fails_each_missed_target() -> None:
    faults = soak.schedule(100.0, 20.0)
    assert [f.kind for f in faults] == list(soak.KINDS)
    assert [f.at_s for f in faults] == [10.0, 30.0, 50.0, 70.0, 90.0]
    ok_changes = [(100.0 + f.at_s + 0.2, "STALE") for f in faults] + \
        [(100.0 + f.at_s + 1.5, "OK") for f in faults]
    ok_changes.sort()
    in_window = [(100.0 + 10.5, 80)]
    rep = soak.analyse(FakeRx(in_window, ok_changes), faults, samples([40.0, 41.0, 42.0]),
                       20.0, 0, 200.0)
    assert rep.ok, rep.checks
    assert rep.faults[0].lost_in_window == 80 and rep.faults[0].recovered_s == pytest.approx(1.5)
    # a loss between faults
    rep = soak.analyse(FakeRx([*in_window, (100.0 + 20.0, 3)], ok_changes), faults,
                       samples([40.0, 41.0]), 20.0, 0, 200.0)
    assert not rep.ok and rep.lost_outside == 3
    # a fault that never recovers
    stuck = [c for c in ok_changes if c[0] < 100.0 + 50.0] + [(100.0 + 50.2, "WARN")]
    rep = soak.analyse(FakeRx([], stuck), faults, samples([40.0]), 20.0, 0, 200.0)
    assert not rep.ok and [r.recovered_s for r in rep.faults][2:] == [None, None, None]
    # RSS growth, fd and thread drift, a bad exit
    assert not soak.analyse(FakeRx([], ok_changes), faults, samples([40.0, 46.0]), 20.0, 0,
                            200.0).ok
    drift = samples([40.0, 40.0])
    drift[1]["fds"] = 11
    assert not soak.analyse(FakeRx([], ok_changes), faults, drift, 20.0, 0, 200.0).ok
    assert not soak.analyse(FakeRx([], ok_changes), faults, samples([40.0]), 20.0, 1, 200.0).ok


# -- two minutes of the real thing ----------------------------------------------------------------

def realtime_permitted() -> bool:
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


@pytest.mark.slow
def test_two_minute_soak_meets_every_target(tmp_path: Path) -> None:
    """As the systemd unit runs it (SCHED_FIFO) where allowed: the soak is about leaks and
    recovery, not about how the loop fares against other jobs on a busy test machine."""
    out = tmp_path / "soak.json"
    rt = ["--realtime"] if realtime_permitted() else []
    proc = subprocess.run([sys.executable, str(SOAK), "--minutes", "2", "--fault-every-s", "20",
                           "--warmup-minutes", "0.5", "--json", str(out), *rt],
                          capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rep = json.loads(out.read_text())
    assert {f["kind"] for f in rep["faults"]} == set(soak.KINDS)
    assert all(f["recovered_s"] is not None for f in rep["faults"])
    assert rep["lost_outside"] == 0
    assert len(rep["samples"]) == 6 and rep["received"] > 100_000
    assert "all targets met" in proc.stdout
