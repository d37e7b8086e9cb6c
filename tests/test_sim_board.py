"""The simulated board over a real pty, driven with pyserial as the daemon drives /dev/ttyACM0."""

from __future__ import annotations

import binascii
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import serial
from cobs import cobs

import firmware_protocol as fp
from firmware_protocol import ErrorCode
from psn_daemon.config.loader import load_config
from psn_daemon.errors import ConfigError
from psn_daemon.sim.board import SimBoard
from psn_daemon.sim.board_config import BoardSimConfig, ClockConfig
from psn_daemon.sim.electronics import ElectronicsConfig, ambient_residual_mv, counts_to_mv
from psn_daemon.sim.scenario import load_scenario, loads_scenario
from psn_daemon.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "config" / "scenarios"
STATIONARY = SCEN / "paper_4_1_stationary.yaml"


def scenario_text(duration_s: float = 10.0, extra: str = "", seed: int = 3) -> str:
    """A stationary-object scenario with optional extra sections (board, faults)."""
    return (f"spec: psn-scenario/1\nname: test\nduration_s: {duration_s}\nseed: {seed}\n"
            f"config: {ROOT / 'config' / 'psn4.yaml'}\n"
            "trajectory: {kind: stationary, q1: 5.0, q2: 70.0}\n" + extra)


def make_scenario(duration_s: float = 10.0, extra: str = "", seed: int = 3):
    return loads_scenario(scenario_text(duration_s, extra, seed), source="<test>", base_dir=SCEN)


def raw_frame(typ: int, seq: int, payload: bytes = b"", version: int = fp.PROTOCOL_VERSION) -> bytes:
    """A frame built by hand, for commands the codec refuses to encode."""
    raw = fp.HEADER.pack(version, typ, seq) + payload
    raw += binascii.crc_hqx(raw, fp.CRC_INIT).to_bytes(2, "big")
    return cobs.encode(raw) + b"\x00"


class Host:
    """A minimal host: pyserial + the protocol's StreamDecoder, as the daemon's link uses them."""

    def __init__(self, port: str, timeout_s: float = 0.05) -> None:
        self.ser = serial.Serial(port, timeout=timeout_s)
        self.dec = fp.StreamDecoder()
        self.seq = 0
        self.frames: list[tuple[float, fp.Frame]] = []   # (host receive time, frame)
        self._cursor = 0                                  # frames before it were matched past

    def close(self) -> None:
        self.ser.close()

    def send(self, msg: fp.Message, version: int = fp.PROTOCOL_VERSION) -> int:
        seq = self.seq
        self.seq += 1
        self.ser.write(fp.encode_frame(msg, seq, version=version))
        return seq

    def send_raw(self, typ: int, payload: bytes = b"", version: int = fp.PROTOCOL_VERSION) -> int:
        seq = self.seq
        self.seq += 1
        self.ser.write(raw_frame(typ, seq, payload, version))
        return seq

    def poll(self) -> list[fp.Frame]:
        data = self.ser.read(self.ser.in_waiting or 1)
        now = time.monotonic()
        got = self.dec.feed(data)
        self.frames.extend((now, f) for f in got)
        return got

    def until(self, pred: Callable[[fp.Frame], bool], timeout_s: float = 3.0) -> fp.Frame:
        """The first frame after the last match that satisfies ``pred`` (reading as needed)."""
        end = time.monotonic() + timeout_s
        i = self._cursor
        while True:
            while i < len(self.frames):
                if pred(self.frames[i][1]):
                    self._cursor = i + 1
                    return self.frames[i][1]
                i += 1
            if time.monotonic() > end:
                raise AssertionError("no matching frame within timeout")
            self.poll()

    def reply(self, seq: int, timeout_s: float = 3.0) -> fp.Ack | fp.Nack:
        f = self.until(lambda f: isinstance(f.msg, fp.Ack | fp.Nack) and f.msg.cmd_seq == seq,
                       timeout_s)
        return f.msg  # type: ignore[return-value]

    def command(self, msg: fp.Message) -> fp.Ack | fp.Nack:
        return self.reply(self.send(msg))

    def samples(self) -> list[fp.Samples]:
        return [f.msg for _, f in self.frames if isinstance(f.msg, fp.Samples)]

    def of(self, cls: type) -> list:
        return [f.msg for _, f in self.frames if isinstance(f.msg, cls)]


@pytest.fixture
def fast_board():
    with SimBoard(make_scenario(10.0), fast=True) as b:
        h = Host(b.port)
        yield b, h
        h.close()


# -- handshake and commands ---------------------------------------------------------------------


def test_info_handshake(fast_board) -> None:
    _board, host = fast_board
    seq = host.send(fp.GetInfo())
    info = host.until(lambda f: isinstance(f.msg, fp.Info)).msg
    ack = host.reply(seq)
    assert isinstance(ack, fp.Ack) and ack.cmd_type == fp.MsgType.GET_INFO
    assert info.simulated and info.protocol_version == fp.PROTOCOL_VERSION
    assert info.n_channels == 4 and info.adc_bits == 12
    assert info.full_scale_mv == 3300.0 and info.gains == (0.5, 2.0, 8.0, 32.0)
    # INFO comes before its ACK.
    kinds = [type(f.msg) for _, f in host.frames]
    assert kinds.index(fp.Info) < kinds.index(fp.Ack)


def test_ping_echoes_the_token(fast_board) -> None:
    _, host = fast_board
    ack = host.command(fp.Ping(0xDEADBEEF))
    assert isinstance(ack, fp.Ack) and ack.detail == 0xDEADBEEF


@pytest.mark.parametrize("typ, payload, code, detail", [
    (0x90, b"", ErrorCode.UNKNOWN_COMMAND, None),                          # unknown type
    (int(fp.MsgType.ACK), bytes(9), ErrorCode.UNKNOWN_COMMAND, None),       # board-to-host type
    (int(fp.MsgType.PING), b"\x01\x02\x03", ErrorCode.BAD_LENGTH, None),
    (int(fp.MsgType.GET_INFO), b"\x00", ErrorCode.BAD_LENGTH, None),
    (int(fp.MsgType.START), (0).to_bytes(2, "little") + (0xF).to_bytes(8, "little") + b"\0\0",
     ErrorCode.BAD_ARGUMENT, 0),                                          # rate 0
    (int(fp.MsgType.START), (5001).to_bytes(2, "little") + (0xF).to_bytes(8, "little") + b"\0\0",
     ErrorCode.BAD_ARGUMENT, 0),                                          # rate > max_rate_hz
    (int(fp.MsgType.START), (1000).to_bytes(2, "little") + (0).to_bytes(8, "little") + b"\0\0",
     ErrorCode.BAD_ARGUMENT, 2),                                          # no channel
    (int(fp.MsgType.START), (1000).to_bytes(2, "little") + (0x1F).to_bytes(8, "little") + b"\0\0",
     ErrorCode.BAD_ARGUMENT, 2),                                          # channel 4 of 4
    (int(fp.MsgType.START), (1000).to_bytes(2, "little") + (0xF).to_bytes(8, "little") + b"\x07\0",
     ErrorCode.BAD_ARGUMENT, 10),                                         # unknown gain mode
    (int(fp.MsgType.START), (1000).to_bytes(2, "little") + (0xF).to_bytes(8, "little") + b"\x01\x09",
     ErrorCode.BAD_ARGUMENT, 11),                                         # fixed gain 9 of 4
    (int(fp.MsgType.SET_GAIN), b"\x07\x00", ErrorCode.BAD_ARGUMENT, 0),   # channel 7 of 4
    (int(fp.MsgType.SET_GAIN), b"\x00\x04", ErrorCode.BAD_ARGUMENT, 1),   # gain 4 of 4
])
def test_bad_commands_are_nacked_with_the_right_code(fast_board, typ, payload, code, detail) -> None:
    _, host = fast_board
    seq = host.send_raw(typ, payload)
    nack = host.reply(seq)
    assert isinstance(nack, fp.Nack), nack
    assert nack.code == code and nack.cmd_type == typ
    if detail is not None:
        assert nack.detail == detail
    # The board is still fine afterwards.
    assert isinstance(host.command(fp.Ping(1)), fp.Ack)


def test_version_mismatch_is_nacked_with_the_board_version(fast_board) -> None:
    _, host = fast_board
    seq = host.send(fp.GetInfo(), version=fp.PROTOCOL_VERSION + 1)
    nack = host.reply(seq)
    assert isinstance(nack, fp.Nack) and nack.code == ErrorCode.VERSION_MISMATCH
    assert nack.detail == fp.PROTOCOL_VERSION


def test_start_while_streaming_is_bad_state_and_stop_is_always_acked(fast_board) -> None:
    _, host = fast_board
    assert isinstance(host.command(fp.Stop()), fp.Ack)            # idle: still ACKed
    assert isinstance(host.command(fp.Start(1000, 0xF)), fp.Ack)
    again = host.command(fp.Start(500, 0xF))
    assert isinstance(again, fp.Nack) and again.code == ErrorCode.BAD_STATE
    assert isinstance(host.command(fp.Stop()), fp.Ack)
    st = host.until(lambda f: isinstance(f.msg, fp.Status) and f.msg.state == fp.BoardState.IDLE)
    assert st.msg.rate_hz == 0


def test_line_noise_from_the_host_is_counted_not_answered(fast_board) -> None:
    _board, host = fast_board
    host.ser.write(b"\x05hello\x00" + b"\x13" * 20 + b"\x00")
    assert isinstance(host.command(fp.Ping(7)), fp.Ack)
    status = host.until(lambda f: isinstance(f.msg, fp.Status), timeout_s=3.0).msg
    assert status.rx_errors >= 2
    assert not host.of(fp.Nack)


def test_set_gain_fixes_a_channel_and_auto_restores_ranging(fast_board) -> None:
    _, host = fast_board
    assert isinstance(host.command(fp.Start(1000, 0xF)), fp.Ack)
    assert isinstance(host.command(fp.SetGain(1, 0)), fp.Ack)
    n0 = len(host.samples())
    host.until(lambda f: isinstance(f.msg, fp.Samples) and len(host.samples()) > n0 + 50)
    assert all(s.gain_idx[1] == 0 for s in host.samples()[n0 + 5:])
    assert isinstance(host.command(fp.SetGain(fp.ALL_CHANNELS, None)), fp.Ack)
    n1 = len(host.samples())
    host.until(lambda f: isinstance(f.msg, fp.Samples) and len(host.samples()) > n1 + 50)
    assert host.samples()[-1].gain_idx[1] > 0      # ranged back up for a ~100 mV signal


def test_channel_mask_selects_channels_and_their_multiplex_offsets(fast_board) -> None:
    _, host = fast_board
    assert isinstance(host.command(fp.Start(1000, 0b1010)), fp.Ack)
    s = host.until(lambda f: isinstance(f.msg, fp.Samples)).msg
    assert s.channels == (1, 3)
    assert s.offsets_us == (0, 50)


# -- streaming ----------------------------------------------------------------------------------


def _stream(host: Host, board: SimBoard, rate_hz: int, mask: int = 0xF, timeout_s: float = 30.0) -> None:
    """START, then read (fast mode is paced by this reader) until the board stops at the end."""
    assert isinstance(host.command(fp.Start(rate_hz, mask)), fp.Ack)
    host.until(lambda f: isinstance(f.msg, fp.Status) and f.msg.state == fp.BoardState.IDLE,
               timeout_s)
    assert board.wait_finished(5.0)


@pytest.mark.parametrize("rate_hz", [500, 1000, 2000])
def test_rate_accuracy_over_10_s_from_board_timestamps(fast_board, rate_hz: int) -> None:
    """Frame count over the span of board timestamps is the commanded rate (within 0.5 %)."""
    board, host = fast_board
    _stream(host, board, rate_hz)
    samples = host.samples()
    assert len(samples) == pytest.approx(10.0 * rate_hz, abs=1)
    unwrap = fp.TimestampUnwrapper()
    t = np.array([unwrap.unwrap(s.t_us) for s in samples])
    measured = (len(t) - 1) / ((t[-1] - t[0]) * 1e-6)
    assert abs(measured / rate_hz - 1.0) < 0.005
    assert set(np.diff(t).tolist()) <= {1_000_000 // rate_hz, 1_000_000 // rate_hz + 1}
    assert host.dec.stats.lost_frames == 0 and host.dec.stats.crc_errors == 0


def test_real_time_pacing_follows_the_host_clock() -> None:
    """In real time, 2 s of board time arrive over about 2 s of host time."""
    with SimBoard(make_scenario(2.0)) as board:
        host = Host(board.port)
        _stream(host, board, 1000, timeout_s=6.0)
        rx = [(t, f.msg) for t, f in host.frames if isinstance(f.msg, fp.Samples)]
        host.close()
    assert len(rx) == pytest.approx(2000, abs=1)
    host_span = rx[-1][0] - rx[0][0]
    board_span = (rx[-1][1].t_us - rx[0][1].t_us) * 1e-6
    assert abs(host_span / board_span - 1.0) < 0.05
    # Frames leave on schedule, not in bursts: the lateness of each frame against its board
    # time (relative to the earliest) is small for almost all frames. A loaded CI machine may
    # deschedule the board thread now and then, so the bound is on the 90th percentile.
    arrival = np.array([t for t, _ in rx])
    sched = np.array([(m.t_us - rx[0][1].t_us) * 1e-6 for _, m in rx])
    late = arrival - sched
    late -= late.min()
    assert np.percentile(late, 90) < 0.02


def test_clock_drift_and_wrap() -> None:
    """The µs counter starts at start_us, wraps at 2**32, and runs (1 + ppm) fast."""
    board_cfg = BoardSimConfig(clock=ClockConfig(drift_ppm=5000.0, start_us=2**32 - 2_000_000))
    with SimBoard(make_scenario(4.0), fast=True, board=board_cfg) as board:
        host = Host(board.port)
        _stream(host, board, 1000)
        host.close()
        fw = board.firmware
        # 1 s of true time is 1 005 000 board µs.
        assert fw.uptime_us(fw.boot_s + 1.0) == 1_005_000
    # The board counts its 1000 Hz in its own (fast) µs: 4 s of true (world) time hold 4020.
    assert len(host.samples()) == pytest.approx(4020, abs=1)
    t_raw = [s.t_us for s in host.samples()]
    assert max(t_raw) > 2**32 - 10_000 and min(t_raw) < 3_000_000     # it wrapped
    unwrap = fp.TimestampUnwrapper()
    t = np.array([unwrap.unwrap(v) for v in t_raw])
    assert np.all(np.diff(t) == 1000)


def test_sim_truth_and_counts_recover_the_world() -> None:
    """SIM_TRUTH carries the world's state; counts converted as the host does give back the
    world's signals to within the electronics' noise."""
    sc = load_scenario(SCEN / "paper_4_3_sinusoid.yaml")
    with SimBoard(sc, fast=True) as board:
        host = Host(board.port)
        seq = host.send(fp.GetInfo())
        info = host.until(lambda f: isinstance(f.msg, fp.Info)).msg
        host.reply(seq)
        _stream(host, board, 1000)
        host.close()
        world = board.world
    samples, truths = host.samples(), host.of(fp.SimTruth)
    assert len(truths) == len(samples) == 20000
    t0 = samples[0].t_us
    k = np.arange(0, 20000, 997)
    ts = np.array([(samples[i].t_us - t0) * 1e-6 for i in k])
    st = world.object_state(ts + 1e-6)
    assert np.allclose([truths[i].q1 for i in k], st.q1, atol=1e-3)
    assert np.allclose([truths[i].q2 for i in k], st.q2, atol=1e-3)
    assert np.allclose([truths[i].lam for i in k], st.lam, atol=1e-6)
    assert all(truths[i].t_us == samples[i].t_us for i in k)
    # Signals: host conversion vs the world's truth at each channel's instant.
    counts = np.array([s.counts for s in samples], dtype=float)
    gains = np.array([s.gain_idx for s in samples])
    y = counts_to_mv(counts, gains, info.full_scale_mv, info.adc_bits, info.gains)
    tt = np.array([(s.t_us - t0) * 1e-6 for s in samples])[:, None] + np.array(samples[0].offsets_us) * 1e-6
    h = world.response(tt + 1e-6) + ambient_residual_mv(tt + 1e-6, ElectronicsConfig())
    resid = (y - h)[10:]
    assert np.abs(resid.mean(axis=0)).max() < 0.1
    assert np.all((resid.std(axis=0) > 0.8) & (resid.std(axis=0) < 1.3))   # ~1 mV rms


def test_60_s_scenario_in_fast_mode_is_much_faster_than_real_time() -> None:
    with SimBoard(make_scenario(60.0), fast=True) as board:
        host = Host(board.port)
        t0 = time.monotonic()
        _stream(host, board, 1000, timeout_s=60.0)
        wall = time.monotonic() - t0
        host.close()
    assert len(host.samples()) == 60000
    assert host.dec.stats.lost_frames == 0
    # About 2.5 s on an idle 2-core machine; the bound leaves room for a heavily loaded CI box.
    assert wall < 30.0, f"60 s of board time took {wall:.1f} s"


def test_fast_mode_waits_for_a_slow_reader() -> None:
    """A host that stops reading loses nothing in fast mode: the board waits."""
    with SimBoard(make_scenario(3.0), fast=True) as board:
        host = Host(board.port)
        assert isinstance(host.command(fp.Start(1000, 0xF)), fp.Ack)
        time.sleep(0.5)                     # the pty fills up; the board must not drop
        assert not board.finished.is_set()
        host.until(lambda f: isinstance(f.msg, fp.Status) and f.msg.state == fp.BoardState.IDLE,
                   timeout_s=30.0)
        host.close()
    assert len(host.samples()) == 3000 and host.dec.stats.lost_frames == 0
    assert board.stats()["board_dropped_tx"] == 0


def test_stop_is_idempotent_and_looks_like_an_unplug() -> None:
    board = SimBoard(make_scenario(5.0), fast=True).start()
    host = Host(board.port)
    assert isinstance(host.command(fp.Ping(3)), fp.Ack)
    board.stop()
    board.stop()
    with pytest.raises(OSError):          # SerialException or EIO, as on an unplug
        for _ in range(20):
            host.poll()
    host.close()


def test_board_section_errors_name_file_and_key() -> None:
    with pytest.raises(ConfigError, match=r"<test>: board\.electronics: .*ascending"):
        make_scenario(extra="board: {electronics: {gains: [2.0, 1.0]}}\n")
    with pytest.raises(ConfigError, match=r"board\.clock\.drift_pm: unknown key.*drift_ppm"):
        make_scenario(extra="board: {clock: {drift_pm: 3}}\n")
    with pytest.raises(ConfigError, match=r"board\.max_rate_hz: expected an integer"):
        make_scenario(extra="board: {max_rate_hz: fast}\n")


def test_shipped_scenarios_load_with_default_board_sections() -> None:
    for p in sorted(SCEN.glob("*.yaml")):
        sc = load_scenario(p)
        assert isinstance(sc.sections["board"], BoardSimConfig), p
    World(load_scenario(STATIONARY), load_config(ROOT / "config" / "psn4.yaml"))


def test_cli_prints_the_port_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    link = tmp_path / "psn-sim"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "psn_daemon.cli.main", "sim", "--scenario", str(STATIONARY),
         "--fast", "--link", str(link)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        assert proc.stdout is not None
        port = proc.stdout.readline().strip()
        assert port == str(link) and os.path.realpath(link).startswith("/dev/pts/")
        host = Host(port)
        assert isinstance(host.command(fp.GetInfo()), fp.Ack)
        host.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10.0) == 0
        assert not link.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_real_time_board_drops_when_the_host_does_not_read() -> None:
    """PROTOCOL.md §1: a full transmit buffer drops frames, counted in STATUS.dropped_tx, and
    the host sees the gap in the sequence numbers."""
    with SimBoard(make_scenario(2.5)) as board:
        host = Host(board.port)
        assert isinstance(host.command(fp.Start(1000, 0xF)), fp.Ack)
        time.sleep(1.5)                     # the pty and the 16 KiB buffer overflow
        idle = host.until(
            lambda f: isinstance(f.msg, fp.Status) and f.msg.state == fp.BoardState.IDLE, 10.0)
        host.close()
        dropped = board.stats()["board_dropped_tx"]
    assert dropped > 100
    assert idle.msg.dropped_tx == dropped
    # Every dropped SAMPLES or SIM_TRUTH frame is a lost sequence number at the host.
    assert host.dec.stats.lost_frames == dropped
