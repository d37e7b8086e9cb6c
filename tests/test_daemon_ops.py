"""Operation: systemd notification, the status socket and CLI, health rules, the run CLI
(signals, exit codes, live status line)."""

from __future__ import annotations

import io
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_daemon_fakes import ROOT

from psn_daemon.cli import status as status_cli
from psn_daemon.cli.main import main
from psn_daemon.cli.run import StatusPrinter, format_status
from psn_daemon.daemon.health import HealthMonitor
from psn_daemon.daemon.notify import Notifier
from psn_daemon.daemon.pipeline import PipelineCounters
from psn_daemon.daemon.status_server import StatusServer, query
from psn_daemon.messages import Health

PSN4 = str(ROOT / "config" / "psn4.yaml")
STATIONARY = str(ROOT / "config" / "scenarios" / "paper_4_1_stationary.yaml")


# -- sd_notify ---------------------------------------------------------------------------------

@pytest.mark.parametrize("abstract", [False, True])
def test_notify_sends_datagrams_to_path_and_abstract_sockets(tmp_path: Path, abstract: bool) -> None:
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"psn-test-{os.getpid()}-{time.monotonic_ns()}"
        srv.bind("\0" + name)
        env = {"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "2000000"}
    else:
        path = str(tmp_path / "notify.sock")
        srv.bind(path)
        env = {"NOTIFY_SOCKET": path}
    srv.settimeout(2.0)
    n = Notifier(env)
    assert n.enabled
    assert n.notify(READY=1, STATUS="streaming")
    assert srv.recv(4096) == b"READY=1\nSTATUS=streaming"
    assert n.notify(WATCHDOG=1)
    assert srv.recv(4096) == b"WATCHDOG=1"
    assert n.watchdog_interval_s == (1.0 if abstract else None)
    n.close()
    srv.close()


def test_notify_without_socket_is_a_no_op_and_a_dead_socket_does_not_raise(tmp_path: Path) -> None:
    assert not Notifier({}).notify(READY=1)
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.notify(READY=1) is False
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "100", "WATCHDOG_PID": "1"}
                    ).watchdog_interval_s is None  # the watchdog is someone else's


# -- status socket -----------------------------------------------------------------------------

def test_status_server_serves_json_and_cli_prints_every_field(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    path = str(tmp_path / "s.sock")
    doc = {"version": 1, "health": "WARN", "reasons": ["NIS average 9 vs expected 4"],
           "link": "streaming", "counters": {"frames": 12, "nis_avg": math.nan},
           "loop_us": {"p50": 20.5, "p99": 80.0}, "estimate": None, "extra_key": 5}
    srv = StatusServer(path, lambda: doc)
    try:
        assert query(path)["counters"]["frames"] == 12
        with pytest.raises(OSError, match="in use"):
            StatusServer(path, lambda: doc)
        rc = main(["status", "--socket", path])
        out = capsys.readouterr().out
        assert rc == 1  # WARN
        for text in ("health   WARN", "NIS average 9", "frames", "nan", "p99", "estimate: none",
                     "extra_key"):
            assert text in out
        assert main(["status", "--socket", path, "--json"]) == 1
        assert json.loads(capsys.readouterr().out.replace("NaN", "null"))["link"] == "streaming"
    finally:
        srv.close()
        srv.close()
    assert not os.path.exists(path)
    assert main(["status", "--socket", path]) == status_cli.EXIT_NO_DAEMON


def test_stale_socket_file_is_replaced(tmp_path: Path) -> None:
    path = str(tmp_path / "s.sock")
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(path)
    dead.close()  # file remains, nobody listens
    srv = StatusServer(path, lambda: {"health": "OK"})
    assert query(path) == {"health": "OK"}
    srv.close()


# -- health rules ------------------------------------------------------------------------------

def counters(**kw: float) -> PipelineCounters:
    c = PipelineCounters()
    for k, v in kw.items():
        setattr(c, k, v)
    return c


def test_health_rules() -> None:
    m = HealthMonitor(4, stale_after_s=0.05)
    assert m.evaluate(0.0, "down", None, counters()) == Health.STALE
    assert m.evaluate(0.1, "handshake", "no INFO within 2 s", counters()) == Health.ERROR
    assert m.evaluate(0.2, "streaming", None, counters(frames=100, samples=100)) == Health.OK
    # silence beyond stale_after_s
    assert m.evaluate(0.3, "streaming", None, counters(frames=100, samples=100)) == Health.STALE
    assert "no samples" in m.reasons[0]
    assert m.evaluate(0.4, "streaming", None, counters(frames=300, samples=300)) == Health.OK
    # divergence within the window
    assert m.evaluate(0.5, "streaming", None,
                      counters(frames=400, samples=400, diverged=1)) == Health.ERROR
    m2 = HealthMonitor(4, stale_after_s=1.0)
    m2.evaluate(0.0, "streaming", None, counters(frames=1, samples=1))
    # 5 % of frames damaged
    assert m2.evaluate(0.1, "streaming", None,
                       counters(frames=1001, samples=1001, frame_errors=50)) == Health.WARN
    m3 = HealthMonitor(4, stale_after_s=1.0)
    m3.evaluate(0.0, "streaming", None, counters(frames=1, samples=1))
    assert m3.evaluate(0.1, "streaming", None, counters(frames=1001, samples=1001,
                                                        out_of_model=2000)) == Health.WARN
    m4 = HealthMonitor(4, stale_after_s=1.0)
    c = counters(frames=1000, samples=1000, nis_avg=40.0, dof_avg=4.0)
    assert m4.evaluate(0.0, "streaming", None, c, estimates_since_reinit=10) == Health.OK
    c.samples = c.frames = 2000
    assert m4.evaluate(0.1, "streaming", None, c, estimates_since_reinit=1500) == Health.WARN
    assert "NIS average 40.00 vs expected 4.00" in m4.reasons[0]


# -- run CLI -----------------------------------------------------------------------------------

def test_status_line_formats_and_overwrites_on_a_tty() -> None:
    doc = {"health": "OK", "link": "streaming", "rates": {"estimates_hz": 999.7},
           "estimate": {"x": [1.0, 0.0, 70.0, 0.0, 0.98], "nis": 3.2},
           "counters": {"nis_avg": 4.1, "dof_avg": 4.0, "crc_errors": 2, "lost_frames": 3,
                        "reinits": 1},
           "loop_us": {"p50": 40.0, "p99": 95.0}, "reasons": []}
    line = format_status(doc)
    assert "1000 est/s" in line and "q2   70.00" in line and "crc 2 lost 3" in line
    buf = io.StringIO()
    p = StatusPrinter(buf, tty=True)
    p(doc)
    p(doc)
    p.close()
    assert buf.getvalue().count("\r") == 2 and buf.getvalue().endswith("\n")
    plain = io.StringIO()
    q = StatusPrinter(plain, tty=False, period_s=60.0)
    q(doc)
    q(doc)
    assert plain.getvalue().count("\n") == 1


def test_run_cli_on_the_sim_ends_cleanly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Real-time pacing: in its own process a fast board streams the 10 s scenario in ~0.5 s, and
    # the status lines would show the silence after it rather than the streaming.
    rc = main(["run", "--config", PSN4, "--sim", STATIONARY, "--duration", "1.5",
               "--status-line", "tty", "--status-socket", str(tmp_path / "s.sock"),
               "--sinks", ""])
    assert rc == 0
    out = capsys.readouterr().out
    assert "OK    | streaming" in out and out.count("\r") >= 2 and out.endswith("\n")


def test_run_cli_config_mismatch_exits_non_zero(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(Path(PSN4).read_text() + "\nboard:\n  gains: [1, 2, 3, 4]\n")
    rc = main(["run", "--config", str(cfg), "--sim", STATIONARY, "--sim-fast",
               "--status-line", "off", "--status-socket", "none"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "expects gains [1.0, 2.0, 3.0, 4.0]" in err and "the board" in err


def test_run_cli_without_port_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--config", PSN4, "--status-socket", "none"]) == 2
    assert "no board port" in capsys.readouterr().err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_stop_cleanly_and_sighup_reloads(tmp_path: Path, sig: int) -> None:
    sock = str(tmp_path / "s.sock")
    notify = tmp_path / "notify.sock"
    nsrv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    nsrv.bind(str(notify))
    nsrv.settimeout(10.0)
    env = {**os.environ, "NOTIFY_SOCKET": str(notify), "WATCHDOG_USEC": "400000"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "psn_daemon.cli.main", "-v", "run", "--config", PSN4, "--sim",
         STATIONARY, "--status-line", "off", "--status-socket", sock, "--sinks", ""],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        got = b""
        while b"READY=1" not in got:
            got += nsrv.recv(4096) + b"|"
        deadline = time.monotonic() + 5
        while b"WATCHDOG=1" not in got and time.monotonic() < deadline:
            got += nsrv.recv(4096) + b"|"
        assert b"WATCHDOG=1" in got
        for _ in range(100):
            if os.path.exists(sock):
                break
            time.sleep(0.05)
        assert query(sock)["link"] == "streaming"
        proc.send_signal(signal.SIGHUP)
        for _ in range(100):
            if query(sock)["reloads"] == 1:
                break
            time.sleep(0.05)
        assert query(sock)["reloads"] == 1 and query(sock)["connects"] == 1
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        nsrv.close()
    assert proc.returncode == 0, err
    assert "sent STOP to the board" in err and "SIGHUP: filter tuning reloaded" in err
    assert not os.path.exists(sock)


# -- the systemd sandbox -----------------------------------------------------------------------

MDWE_CHILD = """
import ctypes, mmap, sys
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN (Linux >= 6.3)
    sys.exit(77)
try:  # the restriction is on: a writable and executable mapping is refused
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit(78)
except PermissionError:
    pass
from psn_daemon.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


def test_daemon_runs_without_writable_executable_memory() -> None:
    """What the unit's MemoryDenyWriteExecute=yes asks: the daemon (numpy, scipy's OpenBLAS,
    the EKF, the simulated board it starts) never maps memory writable and executable. The
    kernel's own MDWE (prctl, inherited by the board's process) stands in for systemd's."""
    proc = subprocess.run(
        [sys.executable, "-c", MDWE_CHILD, "-v", "run", "--config", PSN4, "--sim", STATIONARY,
         "--status-line", "off", "--status-socket", "none", "--sinks", "", "--duration", "3"],
        capture_output=True, text=True, timeout=60)
    if proc.returncode == 77:
        pytest.skip("this kernel has no PR_SET_MDWE")
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r"stopped: (\d+) frames, (\d+) estimates", proc.stderr)
    assert m is not None and int(m.group(2)) > 1000, proc.stderr[-2000:]
