"""Every fault kind of the simulated board shows on the wire as README.md § The simulated board describes.

The shipped ``config/scenarios/faults_*.yaml`` are driven over a real pty with pyserial and
decoded with the protocol's StreamDecoder; its counters and the sequence numbers are the proof.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from test_sim_board import SCEN, Host, make_scenario

import firmware_protocol as fp
from psn_daemon.errors import ConfigError
from psn_daemon.sim.board import SimBoard
from psn_daemon.sim.faults import FaultsConfig


def _wait_idle(host: Host, timeout_s: float = 20.0) -> None:
    host.until(lambda f: isinstance(f.msg, fp.Status) and f.msg.state == fp.BoardState.IDLE, timeout_s)


def _start(host: Host, rate_hz: int = 1000) -> None:
    assert isinstance(host.command(fp.Start(rate_hz, 0xF)), fp.Ack)


def test_corrupted_bytes_cost_only_the_frames_they_hit() -> None:
    with SimBoard(SCEN / "faults_line_noise.yaml", fast=True) as board:
        host = Host(board.port)
        _start(host)
        _wait_idle(host)
        host.close()
        stats = board.stats()
    d = host.dec.stats
    assert stats["fault_bytes_corrupted"] > 50
    assert d.crc_errors + d.cobs_errors + d.truncated > 20
    # Each flipped byte costs about one frame; the rest arrive.
    n = len(host.samples())
    assert 3000 - stats["fault_frames_dropped"] - 2 * stats["fault_bytes_corrupted"] < n < 3000


def test_dropped_frames_are_sequence_gaps() -> None:
    faults = FaultsConfig(drop=make_scenario(
        extra="faults: {drop: {frame_rate: 0.03, from_s: 0.1}}\n").sections["faults"].drop)
    with SimBoard(make_scenario(2.0), fast=True, faults=faults) as board:
        host = Host(board.port)
        _start(host)
        _wait_idle(host)
        host.close()
        dropped = board.stats()["fault_frames_dropped"]
    d = host.dec.stats
    assert dropped > 20
    assert d.lost_frames == dropped and d.seq_gaps > 0
    assert d.crc_errors == 0
    assert len(host.samples()) == 2000 - dropped


def test_stalls_miss_or_buffer_sweeps() -> None:
    with SimBoard(SCEN / "faults_stall.yaml", fast=True) as board:
        host = Host(board.port)
        _start(host)
        _wait_idle(host)
        host.close()
    rx = [f.msg for _, f in host.frames if isinstance(f.msg, fp.Samples)]
    t_us = np.array([s.t_us for s in rx], dtype=np.int64)
    # The hang: one jump of ~300 ms in board time, no sequence gap, overruns reported.
    dt = np.diff(t_us)
    jumps = np.flatnonzero(dt > 1001)
    assert len(jumps) == 1 and 295_000 <= dt[jumps[0]] <= 320_000
    assert host.dec.stats.lost_frames == 0
    overruns = max(s.overruns for s in host.of(fp.Status))
    assert 290 <= overruns <= 320
    # The buffered stall lost nothing: 3 s of sweeps minus the hang's.
    assert len(rx) == 3000 - overruns
    assert any("stall" in m.text for m in host.of(fp.Log))


def test_stalls_are_silences_on_the_host_clock() -> None:
    # Real-time pacing: in fast mode the board keeps the pty full, so during a stall the host is
    # still draining that backlog and sees a silence shorter than the stall by the drain time
    # (~100 ms on a loaded CI machine). In real time the host keeps up: the silence is the stall.
    # The stalls are long (400, 500 ms) because a loaded host alone has shown gaps of ~150 ms.
    scen = make_scenario(2.0, extra="faults: {stalls: [{at_s: 0.3, duration_ms: 500, buffered: false},"
                                    " {at_s: 1.2, duration_ms: 400, buffered: true}]}\n")
    with SimBoard(scen, fast=False) as board:
        host = Host(board.port)
        _start(host)
        _wait_idle(host)
        host.close()
    t_host = np.array([t for t, f in host.frames if isinstance(f.msg, fp.Samples)])
    silences = np.sort(np.diff(t_host))[-2:]
    assert silences[0] > 0.35 and silences[1] > 0.45        # each stall, less 50 ms
    # Everything else arrives at the sweep rate: no third silence of stall length (under half
    # the shortest stall, as before).
    assert np.sort(np.diff(t_host))[-3] < 0.2


def test_unplug_raises_in_pyserial_and_replug_appears_at_the_link(tmp_path: Path) -> None:
    link = tmp_path / "psn-sim"
    with SimBoard(SCEN / "faults_unplug.yaml", fast=True, link=link) as board:
        host = Host(board.port)
        first_pty = os.path.realpath(link)
        _start(host)
        t0 = time.monotonic()
        # read() raises SerialException, in_waiting a bare OSError (EIO), as on a USB unplug;
        # SerialException subclasses OSError, so a host catches both with OSError.
        with pytest.raises(OSError):
            while time.monotonic() - t0 < 10.0:
                host.poll()
        host.close()
        # Unplugged at 1.0 s; what sat in the pty buffer then is lost, as in a real unplug.
        assert 700 < len(host.samples()) <= 1000
        assert not link.exists() or os.path.realpath(link) != first_pty
        # Re-plug: a new pty behind the same link, and a freshly booted board.
        deadline = time.monotonic() + 5.0
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert link.exists() and board.connected.is_set()
        host2 = Host(str(link))
        seq = host2.send(fp.GetInfo())
        assert isinstance(host2.reply(seq), fp.Ack)
        first = host2.frames[0][1]
        assert first.seq == 0 and isinstance(first.msg, fp.Log) and "boot" in first.msg.text
        status = host2.until(lambda f: isinstance(f.msg, fp.Status)).msg
        assert status.state == fp.BoardState.IDLE
        host2.close()
        assert board.stats()["fault_reconnects"] == 1 and board.stats()["pty_opens"] == 2


def test_unplug_without_replug_removes_the_link(tmp_path: Path) -> None:
    link = tmp_path / "psn-sim"
    sc = make_scenario(3.0, "faults: {disconnects: [{at_s: 0.2}]}\n")
    with SimBoard(sc, fast=True, link=link) as board:
        host = Host(board.port)
        _start(host)
        with pytest.raises(OSError):
            for _ in range(1000):
                host.poll()
        host.close()
        time.sleep(0.2)
        assert not link.exists() and board.pty_path is None


def test_reboot_restarts_seq_and_clock_with_garbage_and_a_boot_log() -> None:
    with SimBoard(SCEN / "faults_reboot.yaml", fast=True) as board:
        host = Host(board.port)
        seq = host.send(fp.GetInfo())
        host.reply(seq)
        garbage_at_start = host.dec.stats.garbage_bytes
        _start(host)
        boot = host.until(lambda f: isinstance(f.msg, fp.Log) and "boot #2" in f.msg.text)
        assert boot.seq == 0
        # Idle after the reset: STATUS says so and no SAMPLES follow.
        st = host.until(lambda f: isinstance(f.msg, fp.Status)).msg
        assert st.state == fp.BoardState.IDLE and st.uptime_us < 1_100_000
        n_before = len(host.samples())
        time.sleep(0.2)
        host.poll()
        assert len(host.samples()) == n_before == pytest.approx(1000, abs=2)
        # Re-START: streaming resumes, timestamps restart from start_us.
        _start(host)
        s = host.until(lambda f: isinstance(f.msg, fp.Samples)).msg
        host.close()
    d = host.dec.stats
    assert d.seq_resets == 1
    assert garbage_at_start >= 32              # boot-loader noise before the first reply
    assert d.garbage_bytes >= garbage_at_start + 32   # and again after the reset
    before = [m.t_us for m in host.samples()[:n_before]]
    assert max(before) > 4_294_000_000 and min(before) < 100_000    # wrapped before the reset
    assert 4_294_000_000 <= s.t_us < 4_294_000_000 + 1_000_000      # back to start_us


def test_reboot_with_resume_keeps_streaming() -> None:
    sc = make_scenario(2.0, "faults: {reboots: [{at_s: 0.5, resume: true}]}\n")
    with SimBoard(sc, fast=True) as board:
        host = Host(board.port)
        _start(host)
        _wait_idle(host)
        host.close()
    t = [m.t_us for m in host.samples()]
    assert host.dec.stats.seq_resets == 1
    back = int(np.flatnonzero(np.diff(t) < 0)[0])
    assert back == pytest.approx(500, abs=2)
    assert len(t) == pytest.approx(2000, abs=3)


@pytest.mark.parametrize("yaml_text, fragment", [
    ("faults: {corrupt: {byte_rate: 2.0}}\n", r"faults\.corrupt\.byte_rate: expected a value <= 1"),
    ("faults: {stalls: [{at_s: 1.0}]}\n", r"faults\.stalls\[0\]\.duration_ms: missing required key"),
    ("faults: {stalls: [{at_s: 1.0, duration: 5}]}\n", r"duration_ms"),
    ("faults: {drop: {frame_rate: 0.1, types: [everything]}}\n",
     r"faults\.drop\.types\[0\]: expected one of"),
    ("faults: {drop: {frame_rate: 0.1, from_s: 2, until_s: 1}}\n", r"until_s > from_s"),
    ("faults: {reboot: []}\n", r"did you mean 'reboots'"),
])
def test_fault_section_errors_name_the_key(yaml_text: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        make_scenario(extra=yaml_text)
