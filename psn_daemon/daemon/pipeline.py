"""Wire bytes to estimates, with no I/O: the one path shared by the live loop and replay.

``Pipeline(cfg).feed(chunk, t_host_ns)`` has the stream decoder split the bytes into delimited
wire segments (once: :meth:`firmware_protocol.StreamDecoder.segments`) and decode each. For
every SAMPLES frame it converts counts to mV (:mod:`psn_daemon.daemon.convert`), steps the
supervisor and its EKF (:mod:`psn_daemon.daemon.estimator`) with time taken from the
**board's** timestamps, and hands an :class:`~psn_daemon.messages.Estimate` to the sinks. Host
receive times are carried along for latency only; they never reach the filter (USB serial
delivers in bursts), so a replay of the recorded wire frames reproduces the live estimates bit
for bit, whatever the chunking.

The time step is the unwrapped difference of consecutive SAMPLES ``t_us``, and a reboot or a
long gap restarts the supervisor (:mod:`psn_daemon.daemon.board_clock`), as do each INFO
(handshake) and a reconnect. The sinks' hooks: :mod:`psn_daemon.daemon.fanout`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

from firmware_protocol import ProtocolVersionError, StreamDecoder
from firmware_protocol.framing import Frame
from firmware_protocol.messages import Info, Samples, SimTruth, Status
from psn_daemon.config.board import BoardConfig, board_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.board_clock import BoardTime
from psn_daemon.daemon.board_replies import BoardReplies, describe_info
from psn_daemon.daemon.convert import Converter, check_info, sensor_channels
from psn_daemon.daemon.counters import DecoderTotals, PipelineCounters
from psn_daemon.daemon.estimator import Estimator
from psn_daemon.daemon.fanout import SinkFanout
from psn_daemon.daemon.timing import LatencyRing
from psn_daemon.errors import HandshakeError
from psn_daemon.messages import Estimate, EstimateFlag, Health
from psn_daemon.sinks.base import Sink

log = logging.getLogger(__name__)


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
        self.counters = PipelineCounters()
        self.latency = LatencyRing()
        self.fanout = SinkFanout(sinks, self.counters)
        self.estimator = Estimator(cfg, self.counters, self.fanout)
        #: health stamped on each estimate, set by the live loop's monitor, which answers
        #: ``health_check`` at once where it matters (see :meth:`Estimator.step`; replay: None)
        self.health = Health.OK
        self.health_check: Callable[[], Health] | None = None
        self.info: Info | None = None
        self.last_estimate: Estimate | None = None
        self.control = BoardReplies(self.counters, self.fanout)
        #: command replies (INFO, ACK, NACK) for the handshake, oldest first
        self.replies = self.control.queue
        self._decoder = StreamDecoder()
        self._decoder_totals = DecoderTotals()
        self.board_time = BoardTime(self.counters, self.request_reinit)
        self.request_reinit("start")
        if info is not None:
            self.configure(info)

    @property
    def cfg(self) -> PsnConfig:
        return self.estimator.cfg

    @property
    def last_status(self) -> Status | None:
        """The board's latest STATUS (None before the first)."""
        return self.control.last_status

    @property
    def estimates_at_reinit(self) -> int:
        """``counters.estimates`` when the current lock began (no lock: now)."""
        return self.counters.estimates - self.estimator.estimates_since_lock()

    def configure(self, info: Info) -> None:
        """Adopt a board's INFO: check it against the config and restart the supervisor.

        :raises HandshakeError: if it does not match the config.
        """
        check_info(self.cfg, self.board, info)
        if self.info != info:
            log.info("%s", describe_info(info))
        self.info = info
        self.estimator.converter = Converter(info, self.channels)
        self.request_reinit("board INFO received")

    def request_reinit(self, reason: str) -> None:
        """Drop every track at the next sample; the data acquire the object again."""
        self.estimator.restart(reason)

    def set_filter_config(self, cfg: PsnConfig) -> None:
        """A new filter tuning, keeping the state (SIGHUP): :meth:`Estimator.set_filter_config`
        (:class:`ConfigError` if ``cfg`` has other sensors than the running config)."""
        self.estimator.set_filter_config(cfg)

    def resync(self, t_host_ns: int | None = None) -> None:
        """Forget partial bytes and the sequence/time origin (a new connection): the next frames
        start a fresh decoder, whose counts are added to the running totals. Sinks get
        ``on_resync(t_host_ns)`` (default: now), so a recording can mark the point for replay."""
        self.fanout.resync(time.monotonic_ns() if t_host_ns is None else t_host_ns)
        self._decoder_totals.fold(self._decoder.stats)
        self._decoder = StreamDecoder()
        self.board_time.reset()
        self.request_reinit("reconnected")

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
            self.board_time.sequence(fr.event, fr.seq)
        if type(msg) is Samples:
            est = self._samples(fr.seq, msg, t_host_ns)
            if est is not None:
                out.append(est)
        elif type(msg) is SimTruth:
            c.truth += 1
            self.fanout.truth(self.board_time.at(msg.t_us), msg)  # near the last SAMPLES
        elif type(msg) is Info:
            self.replies.append(msg)
            self.configure(msg)
        else:
            self.control.take(msg)

    def _samples(self, seq: int, s: Samples, t_host_ns: int) -> Estimate | None:
        t0 = time.perf_counter_ns()
        c = self.counters
        c.samples += 1
        e = self.estimator
        if e.converter is None:
            c.samples_before_info += 1
            return None
        bt = self.board_time
        t_us = bt.update(s.t_us, self.cfg.filter.max_gap_s)
        flags = EstimateFlag.SEQ_GAP if bt.take_gap() else EstimateFlag.NONE
        est = e.step(seq, s, t_us, t_host_ns, flags, self.health, self.health_check)
        self.last_estimate = est
        self.fanout.estimate(est, e.detail_due(s, est, self.latency.take_peak_us))
        self.latency.add(time.perf_counter_ns() - t0)
        return est

    def event(self, level: str, text: str) -> None:
        """Publish a daemon state change (connect, disconnect, health) the same way."""
        self.fanout.event(level, text, None)

    def decoder_stats(self) -> dict[str, int]:
        """The decoder's counters summed over every connection."""
        return self._decoder_totals.totals(self._decoder.stats)

    def refresh_counters(self) -> PipelineCounters:
        """Copy the decoder's error counts into :attr:`counters` (cheap; call at ~2 Hz)."""
        self.counters.take_decoder(self.decoder_stats())
        return self.counters
