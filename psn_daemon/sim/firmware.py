"""The simulated board's firmware: command handling, streaming, STATUS/LOG. No I/O.

:class:`Firmware` is driven by :class:`psn_daemon.sim.board.SimBoard` with *simulation time*
``sim_s`` (s since the simulator started; real or virtual, see the board module). It turns
received bytes into replies (:meth:`Firmware.receive`), produces the frames due up to a time
(:meth:`Firmware.produce`) and appends everything it sends, already framed, to :attr:`tx`.

Clocks:

- The board's µs counter: ``uptime_us = floor((sim_s - boot_s) * 1e6 * (1 + drift_ppm 1e-6))``
  and ``t_us = (start_us + uptime_us) mod 2**32`` (SAMPLES/SIM_TRUTH timestamps).
- Sweeps run on the board's own clock: sweep ``k`` of a stream starts at
  ``uptime0 + floor(k * 1e6 / rate_hz)`` µs, so the rate measured in board ticks is exact.
- Scenario time (the world's clock): s since the host's first START; it keeps running across
  STOP, reboots and reconnects (the object does not care about the board).

Every command of ``PROTOCOL.md`` is answered by one ACK or NACK naming its type and sequence
number (GET_INFO: INFO first). NACK codes: UNKNOWN_COMMAND (unknown or board-to-host type),
BAD_LENGTH, BAD_ARGUMENT (``detail`` = payload offset of the bad field), BAD_STATE (START while
streaming), VERSION_MISMATCH (``detail`` = the board's protocol version).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from cobs import cobs

import firmware_protocol as fp
from firmware_protocol import ErrorCode, MsgType
from psn_daemon.sim.board_config import BoardSimConfig
from psn_daemon.sim.electronics import US_PER_S, FrontEnd
from psn_daemon.sim.faults import FaultInjector
from psn_daemon.sim.world import World

log = logging.getLogger(__name__)

U32_MASK = 0xFFFFFFFF
#: Expected payload length of each host-to-board command, bytes (BAD_LENGTH vs BAD_ARGUMENT).
_CMD_LEN = {MsgType.GET_INFO: 0, MsgType.START: 12, MsgType.STOP: 0, MsgType.SET_GAIN: 2,
            MsgType.PING: 4}
#: Payload offsets of START's fields, for BAD_ARGUMENT's detail.
_START_RATE, _START_MASK, _START_MODE, _START_GAIN = 0, 2, 10, 11
#: A stream more than this far behind real time (the host was suspended) skips sweeps, counted
#: as overruns, s. Shorter hiccups of the simulator thread are caught up with correct timestamps.
MAX_BACKLOG_S = 2.0


@dataclass
class FirmwareCounters:
    """Board-side counters; the first three are reported in STATUS."""

    overruns: int = 0
    dropped_tx: int = 0
    rx_errors: int = 0
    frames_sent: int = 0
    samples_sent: int = 0
    commands: int = 0
    boots: int = 0


class Firmware:
    """The board's behaviour for one world.

    :param cfg: the scenario's ``board:`` section.
    :param world: the truth (its ``m`` sensors are the board's channels 0..m-1).
    :param rng: noise of the electronics.
    :param faults: the fault injector (drops and corruption happen as frames are queued).
    :param limit_tx: drop frames (counted in STATUS.dropped_tx) when :attr:`tx` holds more than
        ``cfg.tx_buffer_bytes``; the real-time runner sets it, the fast runner paces instead.
    """

    def __init__(self, cfg: BoardSimConfig, world: World, rng: np.random.Generator,
                 faults: FaultInjector, *, limit_tx: bool = True) -> None:
        self.cfg = cfg
        self.world = world
        self.m = world.m
        if self.m > fp.MAX_CHANNELS:
            raise ValueError(f"{self.m} sensors; the protocol carries at most {fp.MAX_CHANNELS} channels")
        self.front = FrontEnd(cfg.electronics, self.m, rng, faults.cfg.ambient_steps)
        self.faults = faults
        self.limit_tx = limit_tx
        self.counters = FirmwareCounters()
        self.tx = bytearray()
        self.world_t0_s: float | None = None
        self.finished = False
        self._scale = 1.0 + cfg.clock.drift_ppm * 1e-6   # board ticks per true µs
        self._rx = b""
        self.boot(0.0)

    # -- clocks -----------------------------------------------------------------------------------

    def uptime_us(self, sim_s: float) -> int:
        """Board µs since boot at simulation time ``sim_s`` (s)."""
        # The 1e-6 µs keeps float rounding (1.005 * 1e6 = 1004999.9999...) off the tick below.
        return max(0, math.floor((sim_s - self.boot_s) * US_PER_S * self._scale + 1e-6))

    def sim_s_at(self, uptime_us: float) -> float:
        """Simulation time (s) at which the board's uptime reaches ``uptime_us``."""
        return self.boot_s + uptime_us / (US_PER_S * self._scale)

    def ticks(self, uptime_us: int) -> int:
        """The u32 board timestamp of ``uptime_us``."""
        return (self.cfg.clock.start_us + uptime_us) & U32_MASK

    def scenario_s(self, sim_s: float) -> float:
        """Scenario (world) time at ``sim_s``: s since the first START, 0 before it."""
        return 0.0 if self.world_t0_s is None else sim_s - self.world_t0_s

    # -- lifecycle --------------------------------------------------------------------------------

    def boot(self, sim_s: float, *, resume: bool = False) -> None:
        """Power-up or reset at ``sim_s``: seq 0, clock from ``start_us``, idle unless ``resume``."""
        was = (self.rate_hz, self.mask) if getattr(self, "streaming", False) else None
        self.boot_s = sim_s
        self.seq = 0
        self.streaming = False
        self.rate_hz = 0
        self.mask = 0
        self.front.reset()
        self._rx = b""
        self.counters.boots += 1
        self.counters.overruns = self.counters.dropped_tx = self.counters.rx_errors = 0
        self.next_status_us = 0
        # Boot-loader noise (fault injection), then a 0x00 that ends any partial frame at the
        # host's decoder (PROTOCOL.md §2 allows extra delimiters before the first frame).
        self.tx += self.faults.garbage() + b"\x00"
        self._log(fp.LogLevel.INFO, f"boot: psn-sim fw {'.'.join(map(str, self.cfg.firmware_version))}, "
                  f"{self.m} channels, boot #{self.counters.boots}", sim_s)
        if resume and was is not None:
            self._start_stream(sim_s, was[0], was[1])

    # -- transmit ---------------------------------------------------------------------------------

    def _emit(self, msg: fp.Message, kind: str, sim_s: float) -> None:
        """Frame ``msg`` with the next seq and queue it (unless the drop fault eats it)."""
        seq = self.seq
        self.seq = (seq + 1) & U32_MASK
        t = self.scenario_s(sim_s)
        if self.faults.drop(kind, t):
            return
        if self.limit_tx and kind in ("samples", "truth") and len(self.tx) > self.cfg.tx_buffer_bytes:
            self.counters.dropped_tx += 1
            return
        self.tx += self.faults.corrupt(fp.encode_frame(msg, seq), t)
        self.counters.frames_sent += 1

    def _log(self, level: int, text: str, sim_s: float) -> None:
        log.debug("board LOG %s", text)
        self._emit(fp.Log(int(level), text.encode("utf-8")[: fp.MAX_LOG_BYTES].decode("utf-8", "ignore")),
                   "log", sim_s)

    def _status(self, sim_s: float) -> None:
        c = self.counters
        self._emit(fp.Status(self.uptime_us(sim_s), c.overruns & U32_MASK, c.dropped_tx & U32_MASK,
                             c.rx_errors & U32_MASK,
                             fp.BoardState.STREAMING if self.streaming else fp.BoardState.IDLE,
                             self.rate_hz if self.streaming else 0, self.mask), "status", sim_s)

    def info(self) -> fp.Info:
        e = self.cfg.electronics
        return fp.Info(fp.PROTOCOL_VERSION, self.cfg.firmware_version, self.cfg.board_id, self.m,
                       e.adc_bits, self.cfg.max_rate_hz, e.full_scale_mv, tuple(e.gains), simulated=True)

    # -- receive ----------------------------------------------------------------------------------

    def receive(self, data: bytes, sim_s: float) -> None:
        """Consume bytes from the host; replies go to :attr:`tx`."""
        buf = self._rx + data
        while buf:
            used, res = fp.decode_frame(buf)
            if used == 0:
                break
            seg, buf = buf[:used], buf[used:]
            if res is None:
                continue
            if isinstance(res, fp.Frame):
                self._command(res, sim_s)
            else:
                self._bad_command(seg, res, sim_s)
        self._rx = buf

    def _nack(self, typ: int, seq: int, code: ErrorCode, sim_s: float, detail: int = 0) -> None:
        log.info("NACK %s (type 0x%02X seq %d, detail %d)", code.name, typ, seq, detail)
        self._emit(fp.Nack(typ & 0xFF, seq & U32_MASK, code, detail), "reply", sim_s)

    def _ack(self, typ: int, seq: int, sim_s: float, detail: int = 0) -> None:
        self._emit(fp.Ack(typ, seq, detail), "reply", sim_s)

    def _bad_command(self, seg: bytes, res: fp.FrameError, sim_s: float) -> None:
        if isinstance(res, fp.ProtocolVersionError):   # PROTOCOL.md §6: NACK, nothing else
            self._nack(res.msg_type, res.seq, ErrorCode.VERSION_MISMATCH, sim_s, fp.PROTOCOL_VERSION)
        elif isinstance(res, fp.UnknownTypeError):
            self._nack(res.msg_type, res.seq, ErrorCode.UNKNOWN_COMMAND, sim_s)
        elif isinstance(res, fp.MalformedError) and res.msg_type is not None:
            typ, seq = res.msg_type, res.seq or 0
            if typ < 0x80:
                self._nack(typ, seq, ErrorCode.UNKNOWN_COMMAND, sim_s)
                return
            try:
                plen = len(cobs.decode(seg.rstrip(b"\x00"))) - 8
            except cobs.DecodeError:
                plen = -1
            if plen != _CMD_LEN.get(MsgType(typ), plen):
                self._nack(typ, seq, ErrorCode.BAD_LENGTH, sim_s, max(plen, 0))
            else:  # right length, illegal value: only START's gain_mode can fail to decode
                self._nack(typ, seq, ErrorCode.BAD_ARGUMENT, sim_s, _START_MODE)
        else:  # line noise: COBS, CRC, truncation; the seq cannot be trusted, so no reply
            self.counters.rx_errors += 1
            log.debug("bad command bytes: %s", res)

    def _command(self, frame: fp.Frame, sim_s: float) -> None:
        msg, seq = frame.msg, frame.seq
        typ = int(msg.TYPE)
        self.counters.commands += 1
        if typ < 0x80:
            self._nack(typ, seq, ErrorCode.UNKNOWN_COMMAND, sim_s)
        elif isinstance(msg, fp.GetInfo):
            self._emit(self.info(), "reply", sim_s)
            self._ack(typ, seq, sim_s)
        elif isinstance(msg, fp.Ping):
            self._ack(typ, seq, sim_s, msg.token)
        elif isinstance(msg, fp.Stop):
            self._ack(typ, seq, sim_s)
            if self.streaming:
                self._stop_stream(sim_s, "STOP")
        elif isinstance(msg, fp.SetGain):
            n_gains = len(self.cfg.electronics.gains)
            if msg.channel != fp.ALL_CHANNELS and msg.channel >= self.m:
                self._nack(typ, seq, ErrorCode.BAD_ARGUMENT, sim_s, 0)
            elif msg.gain_idx is not None and msg.gain_idx >= n_gains:
                self._nack(typ, seq, ErrorCode.BAD_ARGUMENT, sim_s, 1)
            else:
                self.front.set_gain(None if msg.channel == fp.ALL_CHANNELS else msg.channel, msg.gain_idx)
                self._ack(typ, seq, sim_s)
        elif isinstance(msg, fp.Start):
            self._start_command(msg, seq, sim_s)

    def _start_command(self, msg: fp.Start, seq: int, sim_s: float) -> None:
        typ = int(MsgType.START)
        e = self.cfg.electronics
        n_en = bin(msg.channel_mask).count("1")
        if self.streaming:
            self._nack(typ, seq, ErrorCode.BAD_STATE, sim_s)
        elif not 1 <= msg.rate_hz <= self.cfg.max_rate_hz:
            self._nack(typ, seq, ErrorCode.BAD_ARGUMENT, sim_s, _START_RATE)
        elif msg.channel_mask == 0 or msg.channel_mask >> self.m:
            self._nack(typ, seq, ErrorCode.BAD_ARGUMENT, sim_s, _START_MASK)
        elif not msg.auto_gain and msg.fixed_gain_idx >= len(e.gains):
            self._nack(typ, seq, ErrorCode.BAD_ARGUMENT, sim_s, _START_GAIN)
        elif n_en * e.mux_slot_us * msg.rate_hz > US_PER_S:
            # The sweep of the enabled channels does not fit in one period.
            self._nack(typ, seq, ErrorCode.BAD_ARGUMENT, sim_s, _START_RATE)
        else:
            self.front.set_gain(None, None if msg.auto_gain else msg.fixed_gain_idx)
            self._ack(typ, seq, sim_s)
            self._start_stream(sim_s, msg.rate_hz, msg.channel_mask)

    def _start_stream(self, sim_s: float, rate_hz: int, mask: int) -> None:
        if self.world_t0_s is None:
            self.world_t0_s = sim_s
        self.streaming = True
        self.rate_hz = rate_hz
        self.mask = mask
        self.channels = tuple(i for i in range(self.m) if mask >> i & 1)
        slot = self.cfg.electronics.mux_slot_us
        self.offsets_us = tuple(round(j * slot) for j in range(len(self.channels)))
        self.sweep_k = 0
        self.sweep0_us = self.uptime_us(sim_s) + 1
        self._status(sim_s)   # PROTOCOL.md §3: ACK(START), then STATUS(streaming)
        self._log(fp.LogLevel.INFO, f"streaming {len(self.channels)} channels at {rate_hz} Hz", sim_s)

    def _stop_stream(self, sim_s: float, why: str) -> None:
        self.streaming = False
        self._status(sim_s)   # PROTOCOL.md §3: ACK(STOP), then STATUS(idle)
        self._log(fp.LogLevel.INFO, f"stopped ({why}) after {self.sweep_k} sweeps", sim_s)

    # -- production -------------------------------------------------------------------------------

    def sweep_uptime_us(self, k: int) -> int:
        """Uptime of sweep ``k`` of the current stream, µs (exact integer schedule)."""
        return self.sweep0_us + (k * US_PER_S) // self.rate_hz

    def next_due_s(self) -> float:
        """Simulation time of the next frame the firmware will produce on its own, s."""
        t = self.sim_s_at(self.next_status_us)
        if self.streaming:
            t = min(t, self.sim_s_at(self.sweep_uptime_us(self.sweep_k)))
        return t

    def skip_until(self, sim_s: float) -> None:
        """The firmware was hung until ``sim_s``: sweeps due meanwhile are missed (overruns)."""
        if not self.streaming:
            return
        up = self.uptime_us(sim_s)
        k0 = self.sweep_k
        while self.sweep_uptime_us(self.sweep_k) < up:
            self.sweep_k += 1
        self.counters.overruns += self.sweep_k - k0

    def produce(self, sim_s: float, max_sweeps: int = 1000) -> int:
        """Queue every frame due at or before ``sim_s`` (at most ``max_sweeps`` sweeps).

        :returns: the number of sweeps produced.
        """
        done = 0
        up_now = self.uptime_us(sim_s)
        if self.streaming and up_now - self.sweep_uptime_us(self.sweep_k) > MAX_BACKLOG_S * US_PER_S:
            self.skip_until(sim_s - MAX_BACKLOG_S / 2)   # the host machine was suspended
        while True:
            status_us = self.next_status_us
            end_us = self._end_uptime_us()
            if self.streaming and done < max_sweeps:
                k_up = self.sweep_uptime_us(self.sweep_k)
                if end_us is not None and k_up >= end_us:
                    self.finish(self.sim_s_at(k_up))
                    continue
                if k_up <= up_now and k_up < status_us:
                    limit = min(up_now + 1, status_us, end_us if end_us is not None else status_us)
                    n = self._sweeps_before(limit, min(max_sweeps - done, 200))
                    self._sweeps(n)
                    done += n
                    continue
            if status_us <= up_now:
                self._status(self.sim_s_at(status_us))
                self.next_status_us = status_us + int(self.cfg.status_period_s * US_PER_S)
                continue
            return done

    def _sweeps_before(self, limit_us: int, n_max: int) -> int:
        """How many sweeps from ``sweep_k`` on start before uptime ``limit_us`` (1..n_max)."""
        ks = self.sweep_k + np.arange(n_max, dtype=np.int64)
        ups = self.sweep0_us + (ks * US_PER_S) // self.rate_hz
        return max(1, int(np.searchsorted(ups, limit_us, side="left")))

    def _end_uptime_us(self) -> int | None:
        """Board uptime at which the scenario ends, µs; None once finished or before START."""
        if self.finished or self.world_t0_s is None:
            return None
        end_s = self.world_t0_s + self.world.duration_s
        return math.ceil((end_s - self.boot_s) * US_PER_S * self._scale)

    def finish(self, sim_s: float) -> None:
        """The scenario's ``duration_s`` is reached at ``sim_s``: log it, stop if ``at_end: stop``."""
        if self.finished:
            return
        self.finished = True
        self._log(fp.LogLevel.INFO, f"scenario {self.world.scenario.name!r} complete at "
                  f"{self.world.duration_s:g} s", sim_s)
        if self.cfg.at_end == "stop" and self.streaming:
            self._stop_stream(sim_s, "end of scenario")

    def _sweeps(self, n: int) -> None:
        """Sample, convert and queue ``n`` sweeps (vectorised world, sequential gain loop)."""
        k0 = self.sweep_k
        ks = k0 + np.arange(n, dtype=np.int64)
        ups = self.sweep0_us + (ks * US_PER_S) // self.rate_hz            # (n,) board µs
        offs = np.zeros(self.m)
        for j, ch in enumerate(self.channels):
            offs[ch] = self.offsets_us[j]
        ch_up = ups[:, None] + offs[None, :]                             # (n, m) board µs
        sim = self.boot_s + ch_up / (US_PER_S * self._scale)
        t_world = sim - (self.world_t0_s or 0.0)
        truth = self.world.response(t_world)                             # (n, m) mV
        every = self.cfg.truth_every
        if every:
            st = self.world.object_state(t_world[:, self.channels[0]]).as_vector()
        chans = self.channels
        sel = np.asarray(chans)
        offsets = self.offsets_us
        conv = self.front.convert_batch(truth, t_world)
        flags = (conv.saturated.astype(np.int64) * int(fp.ChannelFlag.SATURATED)
                 | conv.overload.astype(np.int64) * int(fp.ChannelFlag.AMBIENT_OVERLOAD))
        if self.faults.cfg.stuck:
            self.faults.stick(conv.counts, conv.gain_idx, flags, t_world, self.cfg.electronics)
        counts_l = conv.counts[:, sel].tolist()
        gains_l = conv.gain_idx[:, sel].tolist()
        flags_l = flags[:, sel].tolist()
        ups_l = ups.tolist()
        sim_l = sim[:, chans[0]].tolist()
        truth_l = st.tolist() if every else None
        for i in range(n):
            t_us = self.ticks(ups_l[i])
            s_frame = sim_l[i]
            self._emit(fp.Samples(t_us, chans, offsets, tuple(counts_l[i]), tuple(gains_l[i]),
                                  tuple(flags_l[i])), "samples", s_frame)
            self.counters.samples_sent += 1
            if truth_l is not None and (k0 + i) % every == 0:
                q1, v1, q2, v2, lam = truth_l[i]
                self._emit(fp.SimTruth(t_us, q1, v1, q2, v2, lam), "truth", s_frame)
        self.sweep_k = k0 + n
