"""`psn-daemon run --sim` runs the simulated board in its own process (SimBoardProcess): the
port it prints works, the end of the scenario is reported, a bad scenario is a clear error, and
the board never outlives a daemon that was killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from psn_daemon.sim.process import SimBoardProcess, SimProcessError

ROOT = Path(__file__).resolve().parent.parent
STATIONARY = ROOT / "config" / "scenarios" / "paper_4_1_stationary.yaml"


def _short_scenario(tmp_path: Path, duration_s: float) -> Path:
    text = STATIONARY.read_text().replace("duration_s: 10.0", f"duration_s: {duration_s}")
    text = text.replace("config: ../psn4.yaml", f"config: {ROOT / 'config' / 'psn4.yaml'}")
    p = tmp_path / "short.yaml"
    p.write_text(text)
    return p


def test_run_sim_puts_the_board_in_its_own_process_and_stops_at_the_end(tmp_path: Path,
                                                                         monkeypatch) -> None:
    """``run --sim``: no SimBoard in the daemon's process; the daemon streams from the child's
    pty, stops by itself once the child reports the scenario's end, and the child is gone."""
    import psn_daemon.sim.board as board
    import psn_daemon.sim.process as process
    from psn_daemon.cli.main import main

    def no_board_here(*a: object, **k: object) -> None:
        raise AssertionError("a SimBoard was built in the daemon's process")

    monkeypatch.setattr(board.SimBoard, "__init__", no_board_here)
    started: list[SimBoardProcess] = []
    orig = process.SimBoardProcess.start

    def start(self: SimBoardProcess) -> SimBoardProcess:
        started.append(self)
        return orig(self)

    monkeypatch.setattr(process.SimBoardProcess, "start", start)
    t0 = time.monotonic()
    rc = main(["run", "--config", str(ROOT / "config" / "psn4.yaml"), "--sim",
               str(_short_scenario(tmp_path, 1.0)), "--no-stream", "--status-socket", "none",
               "--status-line", "off"])
    assert rc == 0 and time.monotonic() - t0 < 60.0
    (sim,) = started
    assert sim.finished.is_set() and sim.proc is not None and sim.proc.poll() is not None
    assert sim.proc.pid != os.getpid()


def test_a_bad_scenario_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("spec: psn-scenario/1\nname: x\nduration_s: fast\n")
    with pytest.raises(SimProcessError, match=r"did not start: .*bad\.yaml: trajectory: missing"):
        SimBoardProcess(bad).start()


def test_the_board_does_not_outlive_its_parent(tmp_path: Path) -> None:
    """A daemon killed outright (SIGKILL) leaves no board streaming into a pty."""
    code = ("import sys, time; from psn_daemon.sim.process import SimBoardProcess; "
            "s = SimBoardProcess(sys.argv[1]).start(); print(s.proc.pid, flush=True); "
            "time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code, str(STATIONARY)],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            # A zombie (not reaped yet) has gone as far as we can tell.
            with open(f"/proc/{child}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    break
            time.sleep(0.1)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("the simulated board kept running after its parent was killed")
    finally:
        if parent.poll() is None:
            parent.kill()
