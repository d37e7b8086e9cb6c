"""Wire bytes to estimates, with no I/O: the one path shared by the live loop and replay.

``Pipeline(cfg).feed(chunk, t_host_ns)`` has the stream decoder split the bytes into delimited
wire segments (once: :meth:`firmware_protocol.StreamDecoder.segments`) and decode each, and for
every SAMPLES frame converts counts to mV (:mod:`psn_daemon.daemon.convert`), steps
the EKF with tau taken from the **board's** timestamps and hands an
:class:`~psn_daemon.messages.Estimate` to the sinks. Host receive times are carried along for
latency measurement only; they never reach the filter (USB serial delivers in bursts), so a
replay of the recorded wire frames reproduces the live estimates bit for bit, whatever the
chunking.

Time and re-initialisation rules (board clock ``t_us`` is u32 µs, frame ``seq`` u32):

- tau = the unwrapped difference of consecutive SAMPLES ``t_us``. A sequence gap (frames lost
  on the line) is simply a longer prediction, flagged ``SEQ_GAP``.
- The filter re-initialises (flag ``REINIT``, an event, ``counters.reinits``) at the first
  sample after INFO (each handshake), and when the board evidently rebooted: the decoder's
  sequence tracking says the board restarted (seq 0 out of turn, or a STATUS whose uptime went
  back; :class:`firmware_protocol.clock.SeqTracker`), or the timestamp jumps backwards (by more
  than half the u32 range forward), or it jumps forward by more than ``filter.max_gap_s``.
  After a reboot the unwrapped board time restarts from the board's new clock
  (:class:`firmware_protocol.clock.BoardClock`). Duplicate and out-of-order frames are counted
  and dropped by the decoder: they never reach the filter and never re-initialise it.
- A non-finite state or covariance (a diverged filter) is re-initialised the same way and
  counted in ``counters.diverged``.
- Re-acquisition: when no sensor entered the update (all out of model, gated, missing or the
  update rejected, flag ``NO_UPDATE``) for ``filter.reacquire_after`` consecutive estimates, the
  filter has lost the object (e.g. a plain EKF step overshot out of the model's domain) and
  cannot find it again by itself: it is re-initialised from x0, P0 the same way, counted in
  ``counters.reacquisitions`` (and ``reinits``). One WARN event is logged when the object is
  lost; further re-acquisitions are counted, not logged, until the filter has updated for
  ``reacquire_after`` consecutive estimates again.

Sinks receive ``on_raw`` for every delimited wire segment (good or not, and the dropped head of
an overlong run without a delimiter, so a recording keeps everything that arrived),
``on_estimate`` per SAMPLES frame, ``on_truth`` per SIM_TRUTH and ``on_event`` for state
changes.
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
from psn_daemon.daemon.timing import LatencyRing
from psn_daemon.errors import ConfigError, HandshakeError
from psn_daemon.estimation.fast_ekf import FastEkf, StepOut
from psn_daemon.messages import Estimate, EstimateFlag, Health
from psn_daemon.sinks.base import DetailSchedule, Sink, StepDetail

log = logging.getLogger(__name__)
board_log = logging.getLogger("psn_daemon.board")

#: EWMA weight of the running NIS average (about the last 200 estimates)
NIS_ALPHA = 1.0 / 200.0
#: estimates after each re-initialisation left out of the NIS average: the convergence from x0
#: gives NIS values thousands of times the steady state, which would read as inconsistency
NIS_BURN_IN = 500


def _implements(sink: object, hook: str) -> bool:
    """Whether ``sink`` has its own ``hook`` (not :class:`Sink`'s no-op)."""
    f = getattr(sink, hook, None)
    return f is not None and getattr(f, "__func__", f) is not getattr(Sink, hook)


def _make_ekf(cfg: PsnConfig) -> FastEkf:
    """The fast drop-in EKF (scalar path for few sensors, numpy for many)."""
    return FastEkf(cfg)


class Pipeline:
    """Decode → convert → EKF → :class:`Estimate`, for one board (see the module docstring).

    :param cfg: the loaded config (sensors, filter, ``board:`` section).
    :param info: the board's INFO if already known; otherwise the first INFO frame in the
        stream configures the pipeline (SAMPLES before it are counted and skipped).
    :param sinks: receive the hooks of :class:`~psn_daemon.sinks.base.Sink`.
    :raises HandshakeError: (from the constructor or :meth:`feed`) when an INFO does not match
        the config, or the board speaks another protocol version.
    :raises ConfigError: when ``board.channels`` does not match the sensors.
    """

    def __init__(self, cfg: PsnConfig, info: Info | None = None, *, sinks: Sequence[Sink] = ()) -> None:
        self.cfg = cfg
        self.board: BoardConfig = board_config(cfg)
        self.channels = sensor_channels(cfg, self.board)
        self.m = len(cfg.sensors)
        self.ekf = _make_ekf(cfg)
        self.sinks: tuple[Sink, ...] = tuple(sinks)
        self._detail_sinks = tuple(s for s in self.sinks if s.wants_detail)
        #: full detail every this many µs of board time (0: every step); the fastest asker wins
        rates = [s.detail_rate_hz for s in self._detail_sinks]
        self._schedule = DetailSchedule(
            None if any(r is None for r in rates) or not rates
            else max(r for r in rates if r is not None))
        #: the longest step (ns) since the last StepDetail, which reports it (``loop_us``)
        self._loop_max_ns = 0
        #: reused step output of the EKF's ``step_into`` (detail, when a sink wants it, comes
        #: from ``detail_lists``: plain Python lists, no numpy per frame)
        self._out = StepOut(self.m)
        self.max_gap_us = cfg.filter.max_gap_s * 1e6
        self.counters = PipelineCounters()
        self.latency = LatencyRing()
        #: sinks that implement on_raw / on_truth: the base class's no-op is not called per frame
        self._raw_sinks = tuple(s for s in self.sinks if _implements(s, "on_raw"))
        self._truth_sinks = tuple(s for s in self.sinks
                                  if _implements(s, "on_truth") and s.wants_truth)
        #: health stamped on each estimate; the live loop's monitor sets it
        self.health = Health.OK
        #: called (if set) when an estimate would be stamped STALE (samples are flowing again) or
        #: re-initialises the filter (a reboot, a reconnect): the live loop evaluates its health
        #: at once and returns it, instead of at its next tick (replay leaves it None)
        self.health_check: Callable[[], Health] | None = None
        self.info: Info | None = None
        self.converter: Converter | None = None
        self.last_status: Status | None = None
        self.last_estimate: Estimate | None = None
        #: control replies (INFO, ACK, NACK) for the handshake, oldest first
        self.replies: deque[object] = deque(maxlen=64)
        self._decoder = StreamDecoder()
        self._stats_base: dict[str, int] = {}
        self._sink_warned: set[tuple[int, str]] = set()
        #: the board's clock at the last SAMPLES (unwrapped µs in ``_t_us``)
        self._clock = BoardClock()
        self._t_us = 0
        self._reinit = True
        self._reinit_reason = "start"
        #: the next re-initialisation publishes no event (a repeated re-acquisition)
        self._reinit_quiet = False
        #: consecutive estimates without any sensor in the update (for re-acquisition)
        self._no_update_run = 0
        #: a re-acquisition was logged and the filter has not updated for ``reacquire_after``
        #: consecutive estimates since (the object is not found again yet)
        self._lost = False
        self._found_run = 0
        #: ``counters.estimates`` at the last re-initialisation
        self.estimates_at_reinit = 0
        self._gap = False
        if info is not None:
            self.configure(info)

    # -- configuration ------------------------------------------------------------------------

    def configure(self, info: Info) -> None:
        """Adopt a board's INFO: check it against the config and re-initialise the filter.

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

    def request_reinit(self, reason: str, *, quiet: bool = False) -> None:
        """Re-initialise the filter at the next sample (and forget the time origin); ``quiet``
        leaves out the event (the caller has published one)."""
        self._reinit = True
        self._reinit_reason = reason
        self._reinit_quiet = quiet

    def set_filter_config(self, cfg: PsnConfig) -> None:
        """Swap the filter tuning and the sensor model (SIGHUP) without losing the state:
        ``cfg.filter``, ``cfg.object`` and each sensor's pose, eq. (1) calibration and noise
        are taken (the board section and the sinks stay as they are); a new EKF built from them
        continues from the current x, P and time. Live reload and replay both call this with
        the re-read config.

        :raises ConfigError: ``cfg`` has other sensors (names or order) than the running
            config: the channel mapping and the board's START depend on them, so that needs a
            restart.
        """
        if cfg.sensor_names != self.cfg.sensor_names:
            raise ConfigError(f"the sensors changed (from {', '.join(self.cfg.sensor_names)} to "
                              f"{', '.join(cfg.sensor_names)}); that needs a restart",
                              key="sensors")
        merged = dataclasses.replace(self.cfg, filter=cfg.filter, object=cfg.object,
                                     sensors=cfg.sensors, text=cfg.text)
        old = self.ekf
        new = _make_ekf(merged)
        new.reset(x0=np.array(old.x, dtype=float), P0=np.array(old.P, dtype=float))
        new.t = old.t
        for name in ("n_out_of_model", "n_gated", "n_steps", "n_rejected", "n_resets"):
            if hasattr(old, name):
                setattr(new, name, getattr(old, name))
        self.cfg = merged
        self.ekf = new
        self._out = StepOut(self.m)
        self.max_gap_us = merged.filter.max_gap_s * 1e6

    def resync(self, t_host_ns: int | None = None) -> None:
        """Forget partial bytes and the sequence/time origin (a new connection): the next frames
        start a fresh decoder, whose counts are added to the running totals. Sinks get
        ``on_resync(t_host_ns)`` (default: now), so a recording can mark the point for replay."""
        t = time.monotonic_ns() if t_host_ns is None else t_host_ns
        for s in self.sinks:
            hook = getattr(s, "on_resync", None)
            if hook is not None:
                try:
                    hook(t)
                except Exception as exc:
                    self._sink_failed(s, "on_resync", exc)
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
        raw = self._raw_sinks
        for wire, frames in pieces:
            for s in raw:
                try:
                    s.on_raw(wire, t_host_ns)
                except Exception as exc:
                    self._sink_failed(s, "on_raw", exc)
            for fr in frames:
                self._message(fr, t_host_ns, out)

    def _message(self, fr: Frame, t_host_ns: int, out: list[Estimate]) -> None:
        c = self.counters
        c.frames += 1
        seq, msg = fr.seq, fr.msg
        ev = fr.event
        if ev:
            # The decoder's sequence tracking (duplicates and out-of-order frames never arrive).
            if ev == SeqEvent.RESET:
                self._reboot(f"sequence number restarted at {seq}")
            else:
                self._gap = True
        if type(msg) is Samples:
            est = self._samples(seq, msg, t_host_ns)
            if est is not None:
                out.append(est)
        elif type(msg) is SimTruth:
            c.truth += 1
            if self._truth_sinks:
                x = np.array((msg.q1, msg.q1_dot, msg.q2, msg.q2_dot, msg.lam))
                t_us = self._clock.at(msg.t_us)   # relative to the last SAMPLES time
                for s in self._truth_sinks:
                    try:
                        s.on_truth(t_us, x)
                    except Exception as exc:
                        self._sink_failed(s, "on_truth", exc)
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
            self._event("WARN", f"board refused command 0x{msg.cmd_type:02X} (seq {msg.cmd_seq}): "
                                f"{msg.code.name}, detail {msg.detail}")
        elif type(msg) is Log:
            c.board_logs += 1
            board_log.log(int(msg.level) if msg.level in (10, 20, 30, 40) else logging.INFO,
                          "board: %s", msg.text)

    def _reboot(self, why: str) -> None:
        self.counters.reboots += 1
        self._clock.reset()
        self.request_reinit(f"board reboot detected ({why})")

    def _samples(self, seq: int, s: Samples, t_host_ns: int) -> Estimate | None:
        t0 = time.perf_counter_ns()
        c = self.counters
        c.samples += 1
        conv = self.converter
        if conv is None:
            c.samples_before_info += 1
            return None
        flags = EstimateFlag.NONE
        # Board time: unwrap u32 µs; a backwards step or a gap beyond max_gap_s re-initialises.
        clk = self._clock
        d = clk.step(s.t_us)
        if d is None:
            self._t_us = clk.restart(s.t_us)
        elif d < 0:
            c.reboots += 1
            self.request_reinit(f"board reboot detected (time went back from "
                                f"{clk.raw} to {s.t_us} µs)")
            self._t_us = clk.restart(s.t_us)
        else:
            if d > self.max_gap_us and not self._reinit:
                c.time_gaps += 1
                self.request_reinit(f"gap of {d * 1e-6:.3f} s in board time "
                                    f"(max_gap_s {self.cfg.filter.max_gap_s:g})")
            self._t_us = clk.advance(s.t_us, d)
        if self._reinit:
            self.ekf.reset()
            self.estimates_at_reinit = c.estimates
            c.nis_avg = c.dof_avg = math.nan
            c.reinits += 1
            flags |= EstimateFlag.REINIT
            self._reinit = False
            self._gap = False
            self._no_update_run = 0
            if not self._reinit_quiet:
                self._event("INFO", f"filter initialised: {self._reinit_reason}", self._t_us)
            self._reinit_quiet = False
        elif self._gap:
            flags |= EstimateFlag.SEQ_GAP
            self._gap = False
        sig, saturated = conv.signals(s)
        if saturated:
            flags |= EstimateFlag.SATURATED
            c.saturated += 1
        o = self._out
        self.ekf.step_into(self._t_us * 1e-6, sig, o)
        x, P = o.x.copy(), o.P.copy()
        nis, n_used, n_oom, n_gated = o.nis, o.n_used, o.n_out_of_model, o.n_gated
        reinit, rejected = o.reinit, o.rejected
        if not math.isfinite(sum(x.tolist()) + sum(P.ravel().tolist())):  # any NaN/inf entry
            # A diverged filter publishes nothing numeric; restart it from the prior.
            c.diverged += 1
            self.ekf.reset()
            self.request_reinit("filter diverged (non-finite state)")
            self._event("ERROR", "filter diverged: non-finite state or covariance", self._t_us)
            return None
        if reinit and not flags & EstimateFlag.REINIT:
            # The EKF restarted on its own (a gap beyond max_gap_s it saw first).
            flags |= EstimateFlag.REINIT
            self.estimates_at_reinit = c.estimates
            c.nis_avg = c.dof_avg = math.nan
            c.reinits += 1
        if rejected:
            c.rejected += 1
        if n_oom:
            flags |= EstimateFlag.OUT_OF_MODEL
            c.out_of_model += n_oom
        if n_gated:
            flags |= EstimateFlag.GATED
            c.gated += n_gated
        if n_used == 0:
            flags |= EstimateFlag.NO_UPDATE
            c.no_update += 1
            self._no_update_run += 1
            ra = self.cfg.filter.reacquire_after
            if ra is not None and self._no_update_run >= ra:
                self._reacquire(ra)
        else:
            self._no_update_run = 0
            if self._lost:
                # Found again once it has updated for as long as it had to be lost.
                self._found_run += 1
                ra = self.cfg.filter.reacquire_after
                if ra is None or self._found_run >= ra:
                    self._lost = False
            if c.estimates - self.estimates_at_reinit >= NIS_BURN_IN:
                if c.nis_avg != c.nis_avg:  # NaN: first update after the burn-in
                    c.nis_avg = nis
                    c.dof_avg = float(n_used)
                else:
                    c.nis_avg += NIS_ALPHA * (nis - c.nis_avg)
                    c.dof_avg += NIS_ALPHA * (n_used - c.dof_avg)
        health = self.health
        if self.health_check is not None and (health is Health.STALE or int(flags) & 1):
            health = self.health_check()
        est = Estimate(seq=seq, t_board_us=self._t_us, t_host_ns=t_host_ns, x=x, P=P,
                       nis=nis, n_used=n_used, health=health, flags=flags,
                       index=c.estimates)
        c.estimates += 1
        self.last_estimate = est
        if self._detail_sinks:
            # Plain lists and the frame's own tuples, cheaper than numpy arrays at this size; and
            # only at the sinks' rate or when something happened, the other steps pass None.
            # (The live rerun sink asks for none: its logger process rebuilds the detail from
            # the wire; its cost to the loop is in docs/benchmarks.md.)
            counts, gains = conv.raw(s)
            if self._schedule.due(self._t_us, int(flags), gains):
                h_pred, nu, status = self.ekf.detail_lists()
                lm, self._loop_max_ns = self._loop_max_ns, 0
                detail: StepDetail | None = StepDetail(
                    counts=counts, gain_idx=gains, signal=sig, h_pred=h_pred, innovation=nu,
                    status=status, loop_us=lm * 1e-3 if lm else math.nan)
            else:
                detail = None
            for sk in self.sinks:
                try:
                    sk.on_estimate(est, detail if sk.wants_detail else None)
                except Exception as exc:
                    self._sink_failed(sk, "on_estimate", exc)
        else:
            for sk in self.sinks:
                try:
                    sk.on_estimate(est)
                except Exception as exc:
                    self._sink_failed(sk, "on_estimate", exc)
        dt = time.perf_counter_ns() - t0
        self.latency.add(dt)
        if dt > self._loop_max_ns:
            self._loop_max_ns = dt
        return est

    def _reacquire(self, n: int) -> None:
        """No sensor in the update for ``n`` consecutive estimates: restart from x0, P0 at the
        next sample (counted; one WARN event per loss of the object)."""
        self.counters.reacquisitions += 1
        self._found_run = 0
        reason = f"re-acquisition: no sensor used in the update for {n} consecutive estimates"
        if not self._lost:
            self._lost = True
            self._event("WARN", f"filter lost the object ({reason}); re-initialising from x0, "
                                f"P0 (repeats are counted, not logged, until it tracks again)",
                        self._t_us)
        self.request_reinit(reason, quiet=True)

    # -- events and stats ---------------------------------------------------------------------

    def _event(self, level: str, text: str, t_board_us: int | None = None) -> None:
        """A state change: one log line and one ``on_event`` per sink."""
        log.log(logging.ERROR if level == "ERROR" else logging.WARNING if level == "WARN"
                else logging.INFO, "%s", text)
        for s in self.sinks:
            try:
                s.on_event(t_board_us, level, text)
            except Exception as exc:
                self._sink_failed(s, "on_event", exc)

    def _sink_failed(self, sink: Sink, hook: str, exc: Exception) -> None:
        """A sink raised: count it, log the first failure per sink and hook, carry on (a broken
        sink must not stop the estimates reaching the others)."""
        self.counters.sink_errors += 1
        key = (id(sink), hook)
        if key not in self._sink_warned:
            self._sink_warned.add(key)
            log.error("sink %s failed in %s (further failures counted, not logged): %r",
                      getattr(sink, "name", type(sink).__name__), hook, exc)

    def event(self, level: str, text: str) -> None:
        """Publish a daemon state change (connect, disconnect, health) the same way."""
        self._event(level, text, None)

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
