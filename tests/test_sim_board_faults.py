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
from psn_daemon.sim.electronics import ElectronicsConfig, counts_to_mv
from psn_daemon.sim.faults import FaultsConfig
from psn_daemon.sim.world import World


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
    ("faults: {stuck: [{at_s: 1.0}]}\n", r"faults\.stuck\[0\]\.channel: missing required key"),
    ("faults: {stuck: [{channel: 16, at_s: 1.0}]}\n",
     r"faults\.stuck\[0\]\.channel: expected an integer <= 15"),
    ("faults: {stuck: [{channel: 1, at_s: 2.0, until_s: 1.0}]}\n", r"until_s > at_s"),
    ("faults: {stuck: [{channel: 1, at_s: 1.0, value: 3}]}\n",
     r"faults\.stuck\[0\]\.value: unknown key.*use value_mv"),
    ("faults: {ambient_steps: [{at_s: 1.0, ambient: 300}]}\n", r"ambient_steps\[0\]"),
    ("faults: {ambient_steps: [{at_s: 1.0, ambient_mv: -3}]}\n", r"ambient_mv: expected a value >= 0"),
    ("faults: {ambient_steps: [{at_s: 1.0, ambient_mv: 3, channels: [1, 1]}]}\n", r"distinct"),
    ("faults: {occlusions: [{channels: [0], from_s: 1.0}]}\n", r"until_s: missing required key"),
])
def test_fault_section_errors_name_the_key(yaml_text: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=fragment):
        make_scenario(extra=yaml_text)


def test_fault_channels_beyond_the_board_are_refused() -> None:
    sc = make_scenario(extra="faults: {occlusions: [{channels: [0, 4], from_s: 1, until_s: 2}]}\n")
    with pytest.raises(ConfigError, match=r"faults\.occlusions\[0\]\.channels.*4 sensors"):
        SimBoard(sc, fast=True)


def _signals(host: Host) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Board time (s), counts, gain indices and flags of every SAMPLES frame received."""
    rx = host.samples()
    t = np.array([s.t_us for s in rx], dtype=float) * 1e-6
    return (t - t[0], np.array([s.counts for s in rx]), np.array([s.gain_idx for s in rx]),
            np.array([s.flags for s in rx]))


def _stream(scenario_extra: str, duration_s: float) -> tuple[Host, dict]:
    with SimBoard(make_scenario(duration_s, extra=scenario_extra), fast=True) as board:
        host = Host(board.port)
        _start(host)
        _wait_idle(host)
        host.close()
        return host, board.stats()


def test_a_stuck_channel_repeats_one_reading_on_the_wire() -> None:
    host, stats = _stream("faults: {stuck: [{channel: 1, at_s: 0.5, until_s: 1.2}, "
                          "{channel: 3, at_s: 0.8, value_mv: 37.0}]}\n", 1.6)
    t, counts, gains, _ = _signals(host)
    e = ElectronicsConfig()
    mv = counts_to_mv(counts, gains, e.full_scale_mv, e.adc_bits, e.gains)
    before, during, after = t < 0.49, (t > 0.51) & (t < 1.19), t > 1.21
    # channel 1: live (noisy) before, one count at one gain during, live again after
    assert len(np.unique(counts[before, 1])) > 5 and len(np.unique(counts[after, 1])) > 5
    assert len(np.unique(counts[during, 1])) == 1 and len(np.unique(gains[during, 1])) == 1
    # frozen near what it read then: the object's signal at 70 mm (well above the noise)
    assert abs(mv[during, 1][0] - np.median(mv[before, 1])) < 5.0
    # channel 3 reads the given value, to within half an LSB of its gain, for good
    late = t > 0.81
    assert np.ptp(mv[late, 3]) == 0.0
    assert mv[late, 3][0] == pytest.approx(37.0, abs=0.5 * e.lsb_mv(int(gains[late, 3][0])))
    # the other channels are untouched
    assert len(np.unique(counts[during, 0])) > 5
    # 0.7 s of channel 1 and 0.8 s of channel 3 at 1 kHz
    assert stats["fault_stuck_readings"] == pytest.approx(1500, abs=3)


def test_ambient_steps_move_the_residual_and_overload_is_flagged() -> None:
    # 400 -> 2400 mV on every channel (+4 mV after the demodulator), then 6000 mV on channel 0
    host, _ = _stream("faults: {ambient_steps: [{at_s: 0.6, ambient_mv: 2400.0}, "
                      "{at_s: 1.2, ambient_mv: 6000.0, channels: [0]}]}\n", 1.8)
    t, counts, gains, flags = _signals(host)
    e = ElectronicsConfig()
    mv = counts_to_mv(counts, gains, e.full_scale_mv, e.adc_bits, e.gains)
    a, b, c = (t > 0.1) & (t < 0.59), (t > 0.61) & (t < 1.19), t > 1.21
    step = mv[b].mean(axis=0) - mv[a].mean(axis=0)
    np.testing.assert_allclose(step, e.ambient_rejection * 2000.0, atol=0.4)
    overload = int(fp.ChannelFlag.AMBIENT_OVERLOAD)
    assert not (flags[a | b] & overload).any()
    assert (flags[c, 0] & overload).all() and not (flags[c, 1:] & overload).any()


def test_an_occlusion_leaves_the_noise_on_the_board() -> None:
    host, _ = _stream("faults: {occlusions: [{channels: [0, 2], from_s: 0.5, until_s: 1.0}]}\n", 1.5)
    t, counts, gains, _ = _signals(host)
    e = ElectronicsConfig()
    mv = counts_to_mv(counts, gains, e.full_scale_mv, e.adc_bits, e.gains)
    occ, clear = (t > 0.52) & (t < 0.98), (t > 1.02) | (t < 0.48)
    # ambient residual (0.8 mV) and noise only, against tens of mV from the object at 70 mm
    assert np.abs(mv[occ][:, [0, 2]].mean(axis=0) - 0.8).max() < 0.5
    assert (mv[clear][:, [0, 2]].mean(axis=0) > 20.0).all()
    assert (mv[occ][:, [1, 3]].mean(axis=0) > 20.0).all()


def test_the_offline_world_has_the_same_signal_faults() -> None:
    sc = make_scenario(2.0, extra=(
        "faults:\n"
        "  stuck: [{channel: 1, at_s: 0.5}, {channel: 2, at_s: 1.0, until_s: 1.5, value_mv: 9.5}]\n"
        "  ambient_steps: [{at_s: 0.5, ambient_mv: 2400.0, channels: [3]},\n"
        "                  {at_s: 1.5, ambient_mv: 6000.0, channels: [0]}]\n"
        "  occlusions: [{channels: [0], from_s: 0.2, until_s: 0.4}]\n"))
    w = World(sc)
    t = np.arange(0.0, 2.0, 1e-3)
    y = w.sample(t[:, None], w.rng())
    clean = World(make_scenario(2.0))
    y0 = clean.sample(t[:, None], clean.rng())
    h = w.response(t[:, None])
    # stuck: channel 1 holds its noiseless sample at 0.5 s, channel 2 holds 9.5 mV in its window
    assert np.ptp(y[t >= 0.5, 1]) == 0.0
    assert y[t >= 0.5, 1][0] == pytest.approx(h[500, 1], abs=0.125)
    assert (y[(t >= 1.0) & (t < 1.5), 2] == 9.5).all()
    np.testing.assert_array_equal(y[t >= 1.5, 2], y0[t >= 1.5, 2])
    # ambient: channel 3 steps by rejection x 2000 mV; channel 0 is overloaded (NaN) from 1.5 s
    np.testing.assert_allclose(y[t >= 0.5, 3] - y0[t >= 0.5, 3], 0.002 * 2000.0, atol=0.13)
    assert np.isnan(y[t >= 1.5, 0]).all() and not np.isnan(y[t < 1.5]).any()
    # occlusion: the true signal is 0, the sample is noise
    occ = (t >= 0.2) & (t < 0.4)
    assert (h[occ, 0] == 0.0).all() and (h[~occ, 0] > 20.0).all()
    assert y[occ, 0].mean() < 1.0
