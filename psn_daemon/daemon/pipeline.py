"""Wire bytes to estimates, with no I/O: the one path shared by the live loop and replay.

``Pipeline(cfg).feed(chunk, t_host_ns)`` has the stream decoder split the bytes into delimited
wire segments (once: :meth:`firmware_protocol.StreamDecoder.segments`) and decode each. For
every SAMPLES frame it converts counts to mV (:mod:`psn_daemon.daemon.convert`), steps the
supervisor and its EKF (:mod:`psn_daemon.daemon.estimator`) with time taken from the
**board's** timestamps, and hands an :class:`~psn_daemon.messages.Estimate` to the sinks. Host
receive times are carried along for latency only; they never reach the filter (USB serial
delivers in bursts), so a replay of the recorded wire frames reproduces the live estimates bit
for bit, whatever the chunking.

Board time and restarts (board clock ``t_us`` is u32 µs, frame ``seq`` u32):

- the time step is the unwrapped difference of consecutive SAMPLES ``t_us``; a sequence gap
  (frames lost on the line) is a longer prediction, flagged ``SEQ_GAP``;
- the supervisor drops its tracks (flag ``REINIT``, an event, ``counters.reinits``) at the
  first sample after INFO (each handshake), on a reconnect, when the board rebooted (the
  decoder's :class:`firmware_protocol.clock.SeqTracker` says so, or the timestamp jumps
  backwards) and after a gap longer than ``filter.max_gap_s``; the data then acquire the object
  again. Duplicate and out-of-order frames are dropped by the decoder and never reach it;
- acquisition, loss, re-acquisition, divergence and the running NIS average are the
  supervisor's (:mod:`psn_daemon.estimation.supervisor`); each of its transitions is an event.

Sinks receive ``on_raw`` for every delimited wire segment (good or not, and the dropped head of
an overlong run without a delimiter, so a recording keeps everything that arrived),
``on_estimate`` per SAMPLES frame, ``on_truth`` per SIM_TRUTH and ``on_event`` for state
changes (:mod:`psn_daemon.daemon.fanout`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from firmware_protocol import ProtocolVersionError, StreamDecoder
from firmware_protocol.clock import BoardClock, SeqEvent
from firmware_protocol.framing import Frame
from firmware_protocol.messages import Ack, Info, Log, Nack, Samples, SimTruth, Status
from psn_daemon.config.board import BoardConfig, board_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.convert import Converter, check_info, sensor_channels
from psn_daemon.daemon.counters import FRAME_ERROR_KEYS, PipelineCounters, stats_dict
from psn_daemon.daemon.estimator import Estimator
from psn_daemon.daemon.fanout import SinkFanout
from psn_daemon.daemon.timing import LatencyRing
from psn_daemon.errors import ConfigError, HandshakeError
from psn_daemon.messages import Estimate, EstimateFlag, Health
from psn_daemon.sinks.base import Sink, StepDetail

log = logging.getLogger(__name__)
board_log = logging.getLogger("psn_daemon.board")


class Pipeline:
    """Decode → convert → supervisor and EKF → :class:`Estimate`, for one board.

    :param cfg: the loaded config (sensors, filter, supervisor, ``board:`` section).
    :param info: the board's INFO if already known; otherwise the first INFO frame in the
        stream configures the pipeline (SAMPLES before it are counted and skipped).
    :param sinks: receive the hooks of :class:`~psn_daemon.sinks.base.Sink`.
    :raises HandshakeError: (from the constructor or :meth:`feed`) when an INFO does not match
        the config, or the board speaks another protocol version.
    :raises ConfigError: when ``board.channels`` does not match the sensors.
    """

    def __init__(self, cfg: PsnConfig, info: Info | None = None, *, sinks: Sequence[Sink] = ()) -> None:
        self.board: BoardConfig = board_config(cfg)
        self.channels = sensor_channels(cfg, self.board)
        self.m = len(cfg.sensors)
        self.counters = PipelineCounters()
        self.latency = LatencyRing()
        self.fanout = SinkFanout(sinks, self.counters)
        self.sinks = self.fanout.sinks
        self.estimator = Estimator(cfg, self.counters, self.fanout)
        #: health stamped on each estimate; the live loop's monitor sets it
        self.health = Health.OK
        #: called (if set) when an estimate would be stamped STALE (samples flow again) or
        #: re-initialises (a reboot, a reconnect): the live loop evaluates its health at once
        #: and returns it, instead of at its next tick (replay leaves it None)
        self.health_check: Callable[[], Health] | None = None
        self.info: Info | None = None
        self.converter: Converter | None = None
        self.last_status: Status | None = None
        self.last_estimate: Estimate | None = None
        #: control replies (INFO, ACK, NACK) for the handshake, oldest first
        self.replies: deque[object] = deque(maxlen=64)
        self._decoder = StreamDecoder()
        self._stats_base: dict[str, int] = {}
        #: the board's clock at the last SAMPLES (unwrapped µs in ``_t_us``)
        self._clock = BoardClock()
        self._t_us = 0
        self._gap = False
        #: the longest step (ns) since the last StepDetail, which reports it (``loop_us``)
        self._loop_max_ns = 0
        self.request_reinit("start")
        if info is not None:
            self.configure(info)

    @property
    def cfg(self) -> PsnConfig:
        return self.estimator.cfg

    @property
    def estimates_at_reinit(self) -> int:
        """``counters.estimates`` when the current lock began (no lock: now)."""
        return self.counters.estimates - self.estimator.estimates_since_lock()

    # -- configuration ------------------------------------------------------------------------

    def configure(self, info: Info) -> None:
        """Adopt a board's INFO: check it against the config and restart the supervisor.

        :raises HandshakeError: if it does not match the config.
        """
        check_info(self.cfg, self.board, info)
        if self.info != info:
            log.info("board %d: %d channels, %d-bit ADC, %g mV full scale, gains %s, fw %s%s",
                     info.board_id, info.n_channels, info.adc_bits, info.full_scale_mv,
                     list(info.gains), ".".join(map(str, info.firmware_version)),
                     " (simulated)" if info.simulated else "")
        self.info = info
        self.converter = Converter(info, self.channels)
        self.request_reinit("board INFO received")

    def request_reinit(self, reason: str) -> None:
        """Drop every track at the next sample; the data acquire the object again."""
        self.estimator.restart(reason)

    def set_filter_config(self, cfg: PsnConfig) -> None:
        """Swap the filter tuning, the supervisor's thresholds and the sensor model (SIGHUP)
        without losing the state: ``cfg.filter``, ``cfg.object``, the ``supervisor:`` section
        and each sensor's pose, eq. (1) calibration and noise are taken (the board section and
        the sinks stay as they are); every running filter continues from its x, P and time.

        :raises ConfigError: ``cfg`` has other sensors (names or order) than the running
            config: the channel mapping and the board's START depend on them.
        """
        old = self.cfg
        if cfg.sensor_names != old.sensor_names:
            raise ConfigError(f"the sensors changed (from {', '.join(old.sensor_names)} to "
                              f"{', '.join(cfg.sensor_names)}); that needs a restart",
                              key="sensors")
        sections = dict(old.sections)
        if "supervisor" in cfg.sections:
            sections["supervisor"] = cfg.sections["supervisor"]
        self.estimator.reconfigure(dataclasses.replace(
            old, filter=cfg.filter, object=cfg.object, sensors=cfg.sensors, text=cfg.text,
            sections=sections))

    def resync(self, t_host_ns: int | None = None) -> None:
        """Forget partial bytes and the sequence/time origin (a new connection): the next frames
        start a fresh decoder, whose counts are added to the running totals. Sinks get
        ``on_resync(t_host_ns)`` (default: now), so a recording can mark the point for replay."""
        self.fanout.resync(time.monotonic_ns() if t_host_ns is None else t_host_ns)
        self._fold_stats()
        self._decoder = StreamDecoder()
        self._clock.reset()
        self.request_reinit("reconnected")

    # -- input --------------------------------------------------------------------------------

    def feed(self, chunk: bytes, t_host_ns: int) -> list[Estimate]:
        """Process received bytes; returns the estimates of the SAMPLES frames completed.

        :param chunk: bytes as read from the port (any split; partial frames are kept).
        :param t_host_ns: host receive time of ``chunk`` (``time.monotonic_ns()``); stamped on the
            estimates and raw frames, never used by the filter.
        """
        self.counters.bytes += len(chunk)
        out: list[Estimate] = []
        try:
            pieces = self._decoder.segments(chunk)
        except ProtocolVersionError as exc:
            self._pieces(exc.pieces, t_host_ns, out)
            raise HandshakeError(f"protocol version mismatch: {exc}") from exc
        self._pieces(pieces, t_host_ns, out)
        return out

    def _pieces(self, pieces: list[tuple[bytes, list[Frame]]], t_host_ns: int,
                out: list[Estimate]) -> None:
        """Each wire piece to the raw sinks, then its frames in order."""
        for wire, frames in pieces:
            self.fanout.raw(wire, t_host_ns)
            for fr in frames:
                self._message(fr, t_host_ns, out)

    def _message(self, fr: Frame, t_host_ns: int, out: list[Estimate]) -> None:
        c = self.counters
        c.frames += 1
        msg = fr.msg
        if fr.event:
            # The decoder's sequence tracking (duplicates and out-of-order frames never arrive).
            if fr.event == SeqEvent.RESET:
                self._reboot(f"sequence number restarted at {fr.seq}")
            else:
                self._gap = True
        if type(msg) is Samples:
            est = self._samples(fr.seq, msg, t_host_ns)
            if est is not None:
                out.append(est)
        elif type(msg) is SimTruth:
            c.truth += 1
            if self.fanout.truth_sinks:
                x = np.array((msg.q1, msg.q1_dot, msg.q2, msg.q2_dot, msg.lam))
                self.fanout.truth(self._clock.at(msg.t_us), x)   # relative to the last SAMPLES
        elif type(msg) is Status:
            self.last_status = msg
        elif type(msg) is Info:
            self.replies.append(msg)
            self.configure(msg)
        elif type(msg) is Ack:
            self.replies.append(msg)
        elif type(msg) is Nack:
            c.nacks += 1
            self.replies.append(msg)
            self.fanout.event("WARN", f"board refused command 0x{msg.cmd_type:02X} (seq "
                                      f"{msg.cmd_seq}): {msg.code.name}, detail {msg.detail}")
        elif type(msg) is Log:
            c.board_logs += 1
            board_log.log(int(msg.level) if msg.level in (10, 20, 30, 40) else logging.INFO,
                          "board: %s", msg.text)

    def _reboot(self, why: str) -> None:
        self.counters.reboots += 1
        self._clock.reset()
        self.request_reinit(f"board reboot detected ({why})")

    def _board_time(self, t_raw: int) -> None:
        """Unwrap the board's u32 µs into ``_t_us``; a step back (a reboot) or a gap beyond
        ``filter.max_gap_s`` restarts the supervisor."""
        clk = self._clock
        d = clk.step(t_raw)
        if d is None:
            self._t_us = clk.restart(t_raw)
        elif d < 0:
            self.counters.reboots += 1
            self.request_reinit(f"board reboot detected (time went back from {clk.raw} to "
                                f"{t_raw} µs)")
            self._t_us = clk.restart(t_raw)
        else:
            gap_s = self.cfg.filter.max_gap_s
            if d > gap_s * 1e6:
                self.counters.time_gaps += 1
                self.request_reinit(f"gap of {d * 1e-6:.3f} s in board time (max_gap_s {gap_s:g})")
            self._t_us = clk.advance(t_raw, d)

    def _samples(self, seq: int, s: Samples, t_host_ns: int) -> Estimate | None:
        t0 = time.perf_counter_ns()
        c = self.counters
        c.samples += 1
        conv = self.converter
        if conv is None:
            c.samples_before_info += 1
            return None
        self._board_time(s.t_us)
        flags = EstimateFlag.SEQ_GAP if self._gap else EstimateFlag.NONE
        self._gap = False
        sig, saturated = conv.signals(s)
        if saturated:
            flags |= EstimateFlag.SATURATED
            c.saturated += 1
        n = self.estimator.step(self._t_us, sig, flags)
        health = self.health
        if self.health_check is not None and (health is Health.STALE or int(n.flags) & 1):
            health = self.health_check()
        est = Estimate(seq=seq, t_board_us=self._t_us, t_host_ns=t_host_ns, x=n.x, P=n.P,
                       nis=n.nis, n_used=n.n_used, health=health, flags=n.flags,
                       index=c.estimates, track=n.track, track_age_s=n.track_age_s)
        c.estimates += 1
        self.last_estimate = est
        fo = self.fanout
        due = bool(fo.detail_sinks) and fo.schedule.due(self._t_us, int(n.flags), conv.raw(s)[1])
        fo.estimate(est, (lambda: self._detail(s, sig)) if due else None)
        dt = time.perf_counter_ns() - t0
        self.latency.add(dt)
        if dt > self._loop_max_ns:
            self._loop_max_ns = dt
        return est

    def _detail(self, s: Samples, sig: Sequence[float]) -> StepDetail:
        assert self.converter is not None
        counts, gains = self.converter.raw(s)
        h_pred, nu, status = self.estimator.detail_lists()
        lm, self._loop_max_ns = self._loop_max_ns, 0
        return StepDetail(counts=counts, gain_idx=gains, signal=sig, h_pred=h_pred,
                          innovation=nu, status=status, loop_us=lm * 1e-3 if lm else math.nan)

    # -- events and stats ---------------------------------------------------------------------

    def event(self, level: str, text: str) -> None:
        """Publish a daemon state change (connect, disconnect, health) the same way."""
        self.fanout.event(level, text, None)

    def _fold_stats(self) -> None:
        for k, v in stats_dict(self._decoder.stats).items():
            self._stats_base[k] = self._stats_base.get(k, 0) + v

    def decoder_stats(self) -> dict[str, int]:
        """The decoder's counters summed over every connection."""
        cur = stats_dict(self._decoder.stats)
        keys = set(cur) | set(self._stats_base)
        return {k: self._stats_base.get(k, 0) + cur.get(k, 0) for k in sorted(keys)}

    def refresh_counters(self) -> PipelineCounters:
        """Copy the decoder's error counts into :attr:`counters` (cheap; call at ~2 Hz)."""
        st = self.decoder_stats()
        c = self.counters
        c.crc_errors = st.get("crc_errors", 0)
        c.garbage_bytes = st.get("garbage_bytes", 0)
        c.seq_gaps = st.get("seq_gaps", 0)
        c.lost_frames = st.get("lost_frames", 0)
        c.frame_errors = sum(st.get(k, 0) for k in FRAME_ERROR_KEYS)
        return c
