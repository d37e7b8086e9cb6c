"""``psn-daemon view`` against real daemons on simulated boards: several devices in one view
over loopback, and a view on a second host (a network namespace joined by a veth pair)
connected over TCP. Every estimate a daemon streams to its controller is in the view's .rrd
with the same float64 bits, under the device's own subtree."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from psn_daemon.client import EstimateClient
from psn_daemon.config.types import STATE_NAMES
from psn_daemon.viz import style
from psn_daemon.viz.rrd_read import n_blueprints, read_rrd

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "psn4.yaml"
SCENARIO = ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml"
BIN = Path(sys.executable).parent
EXE = str(BIN / "psn-daemon")
ENV = {**os.environ, "RUST_LOG": "error"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _config(tmp: Path, name: str, stream_port: int) -> Path:
    p = tmp / f"{name}.yaml"
    p.write_text(CONFIG.read_text() + f"\nstream:\n  destinations: [127.0.0.1:{stream_port}]\n")
    return p


class _Listener:
    """The controller's side: every streamed estimate, in a thread."""

    def __init__(self) -> None:
        self.client = EstimateClient(port=0)
        self.got: list = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.got.extend(self.client.iter(timeout_s=0.2))

    def stop(self) -> list:
        self._stop.set()
        self._th.join(5)
        return self.got


def _q(path: Path, device: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The .rrd's board times (ns) and state values of one device."""
    d = read_rrd(path)
    pre = style.device_prefix(device)
    t = d[pre + style.state_path("q1")]["t"]
    return t, {n: np.array(d[pre + style.state_path(n)]["Scalars:scalars"])[:, 0] for n in STATE_NAMES}


def _same_as_streamed(path: Path, device: str, got: list) -> None:
    """Every streamed estimate is in the .rrd, bit for bit, and nothing else."""
    t, X = _q(path, device)
    by_t = {int(v): i for i, v in enumerate(t)}
    missing = [e.index for e in got if e.t_board_us * 1000 not in by_t]
    assert not missing, f"{device}: {len(missing)} of {len(got)} streamed estimates are not in the .rrd"
    for e in got:
        i = by_t[e.t_board_us * 1000]
        for j, n in enumerate(STATE_NAMES):
            assert X[n][i].tobytes() == e.x[j].tobytes(), (device, n, e.index)
    assert len(t) == len(got), (device, len(t), len(got))


def _view(args: list[str], ns: str | None = None) -> subprocess.Popen[str]:
    cmd = [EXE, "view", *args]
    if ns is not None:
        cmd = ["ip", "netns", "exec", ns, *cmd]
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def _daemon(args: list[str], ns: str | None = None) -> subprocess.Popen[str]:
    cmd = [EXE, "run", "--status-socket", "none", "--status-line", "off", "--sim", str(SCENARIO),
           "--duration", "3", *args]
    if ns is not None:
        cmd = ["ip", "netns", "exec", ns, *cmd]
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def _wait_line(proc: subprocess.Popen[str], text: str, timeout_s: float) -> list[str]:
    """Read the process's stderr until a line contains ``text``."""
    lines: list[str] = []
    end = time.monotonic() + timeout_s
    assert proc.stderr is not None
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"no {text!r} from the process: {''.join(lines)[-2000:]}")


def _stop_view(v: subprocess.Popen[str]) -> str:
    v.terminate()
    _, err = v.communicate(timeout=60)
    assert v.returncode == 0, err[-3000:]
    return err


@pytest.mark.slow
def test_two_daemons_one_view(tmp_path: Path) -> None:
    """The view listens; two daemons (two simulated boards) connect to it: both appear, each
    under its own subtree with every estimate it streamed, and nothing is lost."""
    vport = _free_port()
    rrd = tmp_path / "two.rrd"
    v = _view(["--listen", f"tcp/127.0.0.1:{vport}", "--rrd", str(rrd), "--wait", "0.1"])
    daemons, listeners = [], []
    try:
        _wait_line(v, "view: showing", 30)
        for name in ("left", "right"):
            lis = _Listener()
            listeners.append(lis)
            daemons.append(_daemon(["--config", str(_config(tmp_path, name, lis.client.port)),
                                    "--zenoh-device", name, "--zenoh-listen",
                                    f"tcp/127.0.0.1:{_free_port()}", "--zenoh-connect",
                                    f"tcp/127.0.0.1:{vport}"]))
        for d in daemons:
            _, err = d.communicate(timeout=90)
            assert d.returncode == 0, err[-3000:]
        got = [lis.stop() for lis in listeners]
        err = _stop_view(v)
    finally:
        for p in (v, *daemons):
            if p.poll() is None:
                p.kill()
    for name, g in zip(("left", "right"), got, strict=True):
        assert len(g) > 1000
        assert f"view: {name}: {len(g)} estimates (0 lost)" in err, err[-2000:]
        _same_as_streamed(rrd, name, g)
    d = read_rrd(rrd)
    for name in ("left", "right"):                        # each with its layout and detail
        assert style.device_prefix(name) + style.SENSORS + "#static" in d
        assert len(d[style.device_prefix(name) + style.sensor_path("s1")]["t"]) > 200
    assert n_blueprints(rrd) >= 1


def _netns_ok() -> str | None:
    """None when network namespaces can be made here, else why not."""
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "no ip command (iproute2)"
    name = f"psn-probe-{uuid.uuid4().hex[:6]}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add fails here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


@contextlib.contextmanager
def _two_hosts() -> Iterator[tuple[str, str, str, str]]:
    """Two network namespaces joined by a veth pair: (ns_a, ip_a, ns_b, ip_b), test addresses
    of a /30 of 10.231.0.0/16 (private, on no other interface here)."""
    tag = uuid.uuid4().hex[:6]
    a, b = f"psn-a-{tag}", f"psn-b-{tag}"
    sub = int(tag[:2], 16) % 64 * 4
    ip_a, ip_b = f"10.231.{sub}.1", f"10.231.{sub}.2"
    va, vb = f"pa{tag}", f"pb{tag}"

    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True)

    try:
        ip("netns", "add", a)
        ip("netns", "add", b)
        ip("link", "add", va, "type", "veth", "peer", "name", vb)
        ip("link", "set", va, "netns", a)
        ip("link", "set", vb, "netns", b)
        for ns, dev, addr in ((a, va, ip_a), (b, vb, ip_b)):
            ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield a, ip_a, b, ip_b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _short_scenario(tmp: Path, duration_s: float) -> Path:
    """The sinusoid scenario, ``duration_s`` long, its config by absolute path."""
    text = SCENARIO.read_text()
    text = re.sub(r"duration_s: [0-9.]+", f"duration_s: {duration_s:g}", text, count=1)
    text = text.replace("config: ../psn4.yaml", f"config: {CONFIG}")
    p = tmp / "short.yaml"
    p.write_text(text)
    return p


@pytest.mark.slow
def test_a_view_on_a_second_host_over_tcp(tmp_path: Path) -> None:
    """The daemon in one namespace (its own child view writes local.rrd); a view in the other
    connects over the veth pair: remote.rrd holds the same estimates as the local view, bit for
    bit, with none lost. The board (simulated in this process, on a pty the daemon waits for)
    starts only once the remote view is connected and has the device's layout, as the daemon
    waits for its own view child: both views have every estimate from the first, however
    late the connection comes on a loaded machine."""
    why = _netns_ok()
    if why is not None:
        pytest.skip(why)
    from psn_daemon.sim.board import SimBoard

    board = SimBoard(_short_scenario(tmp_path, 3.0), link=tmp_path / "board")
    with _two_hosts() as (ns_a, ip_a, ns_b, _):
        port = 17000 + os.getpid() % 20000      # a namespace of its own: no one else listens
        ep = f"tcp/{ip_a}:{port}"
        local, remote = tmp_path / "local.rrd", tmp_path / "remote.rrd"
        cmd = ["ip", "netns", "exec", ns_a, EXE, "run", "--status-socket", "none",
               "--status-line", "off", "--config", str(CONFIG), "--port", str(board.port),
               "--no-stream", "--zenoh-device", "far", "--zenoh-listen", ep, "--rrd", str(local)]
        d = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True, env=ENV)
        v = None
        try:
            # the view retries its connect until the daemon listens, then asks for the layout
            v = _view(["--connect", ep, "--device", "far", "--rrd", str(remote), "--wait", "60"],
                      ns=ns_b)
            _wait_line(v, "view: showing far", 60)
            board.start()
            assert board.wait_finished(60)
            time.sleep(0.5)                     # the last frames through the daemon
            d.send_signal(signal.SIGTERM)
            _, err_d = d.communicate(timeout=90)
            assert d.returncode == 0, err_d[-3000:]
            err = _stop_view(v)
        finally:
            board.stop()
            for p in (v, d):
                if p is not None and p.poll() is None:
                    p.kill()
    assert "view: far:" in err and "(0 lost)" in err, err[-2000:]
    t_l, X_l = _q(local, "far")
    t_r, X_r = _q(remote, "far")
    assert len(t_l) > 2500, len(t_l)            # 3 s at 1 kHz
    np.testing.assert_array_equal(t_r, t_l)     # the same rows, from the first estimate on
    for n in STATE_NAMES:
        assert X_r[n].tobytes() == X_l[n].tobytes(), n
