"""A flood of status clients that connect and never read does not stall the running daemon:
estimates keep flowing at the board's rate with none lost, and the status socket recovers."""

from __future__ import annotations

import importlib.util
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from psn_daemon.client import EstimateClient
from psn_daemon.daemon.status_server import query

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("soak_tool", ROOT / "tools" / "soak.py")
assert _spec is not None and _spec.loader is not None
soak = importlib.util.module_from_spec(_spec)
sys.modules["soak_tool"] = soak
_spec.loader.exec_module(soak)


def test_100_clients_that_never_read_do_not_stall_the_daemon(tmp_path: Path) -> None:
    client = EstimateClient(port=0)
    (tmp_path / "psn.yaml").write_text(soak.config_yaml(client.port))
    (tmp_path / "sc.yaml").write_text(soak.scenario_yaml([], 60.0))
    sock = str(tmp_path / "status.sock")
    proc = subprocess.Popen(
        [sys.executable, "-m", "psn_daemon.cli.main", "run", "--config", str(tmp_path / "psn.yaml"),
         "--sim", str(tmp_path / "sc.yaml"), "--sim-keep-running", "--status-socket", sock,
         "--status-line", "off", "--sinks", "udp_stream"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    rx = soak.Receiver(client)
    th = threading.Thread(target=rx.run, daemon=True)
    th.start()
    stuck: list[socket.socket] = []
    try:
        deadline = time.monotonic() + 60
        while rx.n < 2000 and time.monotonic() < deadline:  # streaming, filter converged
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.05)
        assert rx.n >= 2000
        fds0 = len(os.listdir(f"/proc/{proc.pid}/fd"))
        n0, t0 = rx.n, time.monotonic()
        for wave in range(3):  # 3 waves of 100 clients, 1 s apart
            for i in range(100):
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
                s.setblocking(False)
                try:
                    s.connect(sock)
                    if (i + wave) % 2:
                        s.send(b"status\n")  # ask, never read; the rest never even ask
                except (BlockingIOError, ConnectionRefusedError):
                    pass  # the backlog is full: that is the kernel saying no, not the daemon
                except (BrokenPipeError, ConnectionResetError):
                    pass  # beyond the server's client limit: answered busy and closed
                stuck.append(s)
            time.sleep(1.0)
        elapsed = time.monotonic() - t0
        got = rx.n - n0
        # estimates kept flowing at the board's 1 kHz, and none went missing
        assert got > 0.9 * 1000 * elapsed, (got, elapsed)
        assert not rx.sample_gaps and not rx.index_gaps, (rx.sample_gaps, rx.index_gaps)
        assert all(h == "OK" for _, h in rx.health_changes[-1:])
        for s in stuck:
            s.close()
        stuck.clear()
        time.sleep(2.5)  # every connection the server held has timed out
        assert query(sock)["health"] == "OK"
        for _ in range(20):  # the server closes our query's connection right after answering
            if len(os.listdir(f"/proc/{proc.pid}/fd")) <= fds0:
                break
            time.sleep(0.05)
        assert len(os.listdir(f"/proc/{proc.pid}/fd")) <= fds0
    finally:
        for s in stuck:
            s.close()
        proc.terminate()
        try:
            proc.wait(20)
        finally:
            if proc.poll() is None:
                proc.kill()
        rx.stop()
        th.join(2)
        client.close()
    assert proc.returncode == 0
