"""The rerun sink: live inspection of the daemon in the rerun viewer, recorded to an .rrd file.

Hot path: the loop's hooks append to a buffer of the loop thread's what the loop has anyway:
each raw wire segment (:meth:`RerunSink.on_raw`) and each estimate's controller datagram
(:meth:`RerunSink.on_estimate`: the bytes the stream sink has just sent, so an estimate is
packed once per step; packed here when there is no stream). The loop builds no step detail
and no truth array for this sink: the logger process rebuilds both from these records
(:mod:`psn_daemon.viz.wire_replay`). Every :data:`ROWS_PER_PUT` estimates (and at an event
of the loop thread's, such as a disconnect, at a reloaded tuning, and at close) the buffer
goes into a shared-memory ring
(:class:`psn_daemon.viz.ring.ShmRing`: a ``memcpy``, no system call) that the **rerun logger
process** (:mod:`psn_daemon.viz.logger_proc`) empties once per batch period; events from any thread go
through its pipe (one non-blocking write each).
There is no thread in the daemon's process: the batching (every
``batch_period_ms``, 50 ms by default) and every rerun call happen in the logger process,
which reads the rows back as columns (``np.frombuffer``) and logs each batch in a few calls
into the .rrd file and the gRPC server.
So nothing of rerun ever holds the GIL the 1 kHz loop needs. While the ring is full (the logger
more than ~2 s behind) records wait in memory, up to :data:`MAX_BACKLOG`; beyond that they are
dropped, counted and logged. :meth:`close` sends what is left and waits for the file's footer.

Outputs (see :class:`psn_daemon.config.rerun.RerunConfig` and docs/live-view.md):
- an .rrd file (``--rrd PATH``);
- a gRPC server a viewer can attach to at any time, receiving the buffered history
  (``--rerun-serve [PORT]``, loopback unless ``--rerun-bind`` says otherwise), bounded by
  ``server_memory_limit``;
- optionally a native viewer (``--spawn-viewer``; skipped with a log line where there is no
  display) and the web viewer (``--web-viewer PORT``).

Bad settings never stop the estimator: a busy port, an unwritable path or a missing display
each give one clear ERROR log line and the sink carries on with what works (or, if nothing
does, the daemon runs without rerun).

Offline (replay): ``RerunSink.offline(path, cfg)`` has no thread and no child process: it
writes in the caller's thread, so a replay faster than real time loses nothing.

Times are board time (µs) on the ``board_time`` timeline.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import os
import pickle
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from psn_daemon.client import DATAGRAM
from psn_daemon.config.rerun import RerunConfig, add_rerun_arguments, add_rrd_argument, settings_from
from psn_daemon.config.types import PsnConfig
from psn_daemon.messages import Estimate
from psn_daemon.model.measurement import SensorArray
from psn_daemon.sinks.base import Sink, StepDetail
from psn_daemon.sinks.udp_stream import DatagramPacker
from psn_daemon.viz.batch import (
    Batch,
    DetailColumns,
    EstimateColumns,
    OpenInfo,
    RrdWriteError,
    ViewScales,
)
from psn_daemon.viz.logger_proc import CONFIG, EST, HEAD, LEVELS, RAW, event_record

log = logging.getLogger(__name__)

#: Offline mode writes every this many estimates.
OFFLINE_BATCH = 200
#: Live: records held in memory while the logger's ring (or, for events, its pipe) is full
#: (about 20 s at 1 kHz beyond the ring's ~2 s); beyond it they are dropped and counted.
MAX_BACKLOG = 20_000
#: Live: queued blocks of records moved on per call, faster than they arrive.
FLUSH_PER_CALL = 32
#: Live: the loop thread's records go into the ring every this many estimates. The other steps
#: only append to a buffer: a step's hooks then touch a few objects instead of the ring's code
#: and memory, which at 1 kHz run cache-cold and slow the rest of the step too (the sink's cost
#: to the loop is in docs/benchmarks.md). 8 estimates: 8 ms at 1 kHz, well inside the logger's
#: batch period (20-50 ms).
ROWS_PER_PUT = 8
#: Live: ... or as soon as this many bytes wait (raw frames with no estimate among them, e.g. a
#: board that sends only line noise or STATUS, must not pile up in the loop's memory).
MAX_PENDING_BYTES = 16 * 1024

__all__ = ["RerunSink", "add_rerun_arguments", "add_rrd_argument", "create", "settings_from"]


def create(cfg: PsnConfig, args: argparse.Namespace | None) -> RerunSink | None:
    """Registry factory: the rerun sink for ``cfg`` and the CLI ``args``, or None when rerun is
    not asked for. Its outputs open in the background; if none works, that is logged and the
    sink drops everything (the daemon runs on)."""
    try:
        s = settings_from(cfg.sections.get("rerun"), args)
    except ValueError as exc:
        log.error("rerun: %s; running without rerun", exc)
        return None
    if not s.active:
        return None
    return RerunSink(s, cfg)


class RerunSink(Sink):
    """Logs every estimate, its step detail, truth and events to rerun, off the real-time loop.

    :param settings: the merged rerun settings.
    :param cfg: the daemon's config (sensor poses, radius) for the gripper view.
    :param recording_id: rerun recording id (default: a new random one).
    :param threaded: False for offline use: no thread, no process; writes in the caller's thread.
    :param derive: events derived from the data (see :data:`psn_daemon.viz.writer.ALL_DERIVED`).
    :param announce: where the start-up lines (viewer command, URLs) go; default stderr.
    """

    name = "rerun"
    wants_detail = True
    #: the controller stream sink whose datagram this sink forwards (set by
    #: :func:`psn_daemon.sinks.registry.build_sinks`); None: it packs its own
    wire_source: Any = None

    def __init__(self, settings: RerunConfig, cfg: PsnConfig, *, recording_id: str | None = None,
                 threaded: bool = True, derive: frozenset[str] = frozenset({"gain", "gated"}),
                 announce: Callable[[str], None] | None = None) -> None:
        self.settings = settings
        self.wants_detail = settings.detail
        self.detail_rate_hz = settings.detail_rate_hz
        self.problems: list[str] = []    # every setting that could not be honoured, in words
        self.info = OpenInfo()
        self._announce = announce or (lambda line: print(line, file=sys.stderr, flush=True))
        self._threaded = threaded
        self._q: collections.deque[tuple[Any, ...]] = collections.deque()   # offline mode
        self._dropped = 0
        self._last_t_us: int | None = None
        self._pending_events: list[tuple[str, str]] = []   # events before the first board time
        self._closed = False
        self.arr = SensorArray.from_config(cfg)
        rid = recording_id or str(uuid.uuid4())
        scales = ViewScales.from_config(cfg.filter.rate_hz, cfg.r_diag())
        self._proc: Any = None
        self._rec: Any = None
        self.active = True
        self._ready = threading.Event()
        if threaded:
            from psn_daemon.viz.logger_proc import LoggerProcess

            self._proc = LoggerProcess(settings, self.arr, rid, derive, scales, cfg)
            self._proc.on_problem = self.problems.append
            self._proc.on_ready = self._on_ready
            self._proc.on_gone = self._on_gone
            try:
                self._proc.start()
            except OSError as exc:
                log.error("rerun: cannot start the logger process (%s); the daemon runs without "
                          "rerun", exc)
                self.problems.append(str(exc))
                self.active = False
                self._closed = True
                self._proc = None
                self._ready.set()
                return
            self._init_rows()
        else:
            from psn_daemon.viz.recording import Recording

            self._rec = Recording(settings, self.arr, recording_id=rid, derive=derive, scales=scales)
            self._on_ready(self._rec.info)

    def _init_rows(self) -> None:
        """The live path's preallocated parts of a record (see the module docstring)."""
        # The loop builds no StepDetail and no truth array for this sink: the logger process
        # rebuilds both from the raw frames (wants_* is read by the pipeline, per instance).
        self.wants_detail = False
        self.wants_truth = False
        self._fd = self._proc.fd
        self._est_head = HEAD.pack(EST, DATAGRAM.size)
        #: record headers of raw segments by length (frames are short; longer ones packed)
        self._raw_heads = [HEAD.pack(RAW, n) for n in range(256)]
        self._packer = DatagramPacker()         # when no stream sink packed the estimate
        self._ring = self._proc.ring
        # The loop thread's rows since the last put (only that thread touches them).
        self._rows = bytearray()
        self._nrows = 0
        self._loop_thread: int | None = None    # its ident, from the first estimate
        # ... and blocks of them (bytes, records) while the ring is full.
        self._backlog: collections.deque[tuple[bytes, int]] = collections.deque()
        self._backlog_n = 0                     # records in the backlog
        self._events_lock = threading.Lock()   # events may come from other threads
        self._wlock = threading.Lock()          # ... so their writes and queue are serialised
        self._ev_queue: collections.deque[bytes] = collections.deque()   # events the pipe refused

    def _put_rows(self) -> None:
        """The loop thread's buffered rows into the ring, or, while it is full (or blocks are
        already queued), into the backlog: in memory, up to :data:`MAX_BACKLOG` records, each
        later call moving at most :data:`FLUSH_PER_CALL` blocks on; beyond it they are dropped
        (counted; logged at the 1st, 2nd, 4th, ... and every 1000th)."""
        rows = self._rows
        if not rows:
            return
        n = max(self._nrows, 1)                 # a block of raw records alone counts as one
        q = self._backlog
        if q or not self._ring.put(rows):
            if self._backlog_n + len(self._ev_queue) + n > MAX_BACKLOG:
                self._drop(n)
            else:
                q.append((bytes(rows), n))
                self._backlog_n += n
            self._flush_backlog(FLUSH_PER_CALL)
        rows.clear()
        self._nrows = 0

    def _drop(self, n: int = 1) -> None:
        d0 = self._dropped
        self._dropped += n
        if self._dropped.bit_length() > d0.bit_length() or self._dropped // 1000 > d0 // 1000:
            log.warning("rerun: the logger process is behind (%d records queued); %d records "
                        "dropped so far", self._backlog_n + len(self._ev_queue), self._dropped)

    def _flush_backlog(self, most: int) -> bool:
        """Move up to ``most`` queued blocks into the ring (loop thread); True when the queue is
        empty."""
        q, ring = self._backlog, self._ring
        for _ in range(most):
            if not q:
                return True
            if not ring.put(q[0][0]):
                return False
            self._backlog_n -= q.popleft()[1]
        return not q

    def _write(self, data: bytes) -> None:
        """One event record into the pipe (any thread). When the pipe is full (the logger process
        starved for long), events queue with the rows' limit."""
        with self._wlock:
            q = self._ev_queue
            if q:
                if self._backlog_n + len(q) >= MAX_BACKLOG:
                    self._drop()
                    return
                q.append(data)
                self._flush_events()
                return
            try:
                k = os.write(self._fd, data)    # <= PIPE_BUF bytes: all or nothing
            except BlockingIOError:
                k = 0
            except OSError as exc:              # the logger process has gone
                self._gone(exc)
                return
            if k < len(data):                   # (only a long event can be cut)
                q.append(data[k:])

    def _flush_events(self) -> bool:
        """Move queued events into the pipe (under ``_wlock``); True when none is left."""
        q = self._ev_queue
        while q:
            try:
                k = os.write(self._fd, q[0])
            except BlockingIOError:
                return False
            except OSError as exc:
                self._gone(exc)
                q.clear()
                return True
            if k < len(q[0]):                   # a long record cut by a full pipe: the rest next
                q[0] = q[0][k:]
                return False
            q.popleft()
        return True

    def _on_gone(self) -> None:
        self._closed = True                     # nothing reads the ring any more

    def _gone(self, exc: OSError) -> None:
        self._closed = True
        if self._proc is not None:
            self._proc.gone(exc)

    def _drain_backlog(self, timeout_s: float = 5.0) -> None:
        """At close: wait until every queued record is in the ring or the pipe (the child is
        reading)."""
        end = time.monotonic() + timeout_s
        while True:
            with self._wlock:
                done = self._flush_backlog(MAX_BACKLOG) & self._flush_events()
            if done:
                return
            if time.monotonic() > end:
                log.error("rerun: %d queued records not delivered at close (the logger process "
                          "does not read)", self._backlog_n + len(self._ev_queue))
                return
            time.sleep(0.01)

    @property
    def dropped(self) -> int:
        """Live records dropped because the logger process fell behind."""
        return self._dropped if self._threaded else 0

    def _on_ready(self, info: OpenInfo | None) -> None:
        """The outputs are open (or not): announce them. Runs once, in whatever thread."""
        if info is None:
            info = OpenInfo(problems=["the rerun logger process died at start-up"])
        self.info = info
        self.problems.extend(info.problems)
        if not info.active:
            self.active = False
            self._closed = self._closed or self._threaded   # nothing to write to: stop packing
            log.error("rerun: no output could be opened (%s); the daemon runs without rerun",
                      "; ".join(self.problems) or "nothing configured")
        for line in info.announce:
            self._announce(line)
        self._ready.set()

    def wait_ready(self, timeout_s: float = 60.0) -> OpenInfo:
        """Block until the outputs are open (the logger process takes ~1-2 s to start)."""
        self._ready.wait(timeout_s)
        return self.info

    @classmethod
    def offline(cls, path: str | Path, cfg: PsnConfig, *,
                derive: frozenset[str] = frozenset({"gain", "gated"})) -> RerunSink:
        """A file-only sink for replay: every hook writes in the caller's thread.

        :raises RrdWriteError: (an OSError) when the file cannot be written.
        """
        sink = cls(RerunConfig(rrd=str(path)), cfg, threaded=False, derive=derive,
                   announce=lambda line: log.info("%s", line))
        if not sink.active:
            raise RrdWriteError(f"cannot write {path}: {'; '.join(sink.problems)}")
        return sink

    # -- what the start-up achieved ------------------------------------------------------------

    @property
    def url(self) -> str | None:
        """The gRPC URL a viewer connects to (None without a server)."""
        return self.wait_ready().url

    @property
    def web_url(self) -> str | None:
        return self.wait_ready().web_url

    @property
    def rrd_path(self) -> Path | None:
        rrd = self.wait_ready().rrd
        return Path(rrd) if rrd else None

    # -- hooks (real-time loop thread: enqueue only) -------------------------------------------

    def on_estimate(self, est: Estimate, detail: StepDetail | None = None) -> None:
        """Live: pack one row into a buffer. Offline: enqueue (the Estimate and StepDetail are
        frozen with owned arrays, so no copy)."""
        if self._closed:
            return
        if self._threaded:
            # The controller datagram: the stream sink's bytes when it has just sent this
            # estimate (packed once per step), else packed here (sent now, for the latency plot).
            src = self.wire_source
            wire = src.wire_of(est) if src is not None else None
            if wire is None:
                wire = self._packer.pack(est, time.monotonic_ns())
            rows = self._rows
            rows += self._est_head
            rows += wire
            self._nrows += 1
            if self._nrows >= ROWS_PER_PUT:
                if self._loop_thread is None:
                    self._loop_thread = threading.get_ident()
                self._put_rows()
            self._last_t_us = est.t_board_us
            if self._pending_events:       # connect/handshake before any board time
                self._flush_pending(est.t_board_us)
            return
        self._q.append(("e", est, detail))
        if not self._threaded and len(self._q) >= OFFLINE_BATCH:
            self._drain()

    def on_raw(self, wire: bytes, t_host_ns: int) -> None:
        """Live: one received wire segment into the buffer, in order with the estimates (the
        logger process decodes INFO, SAMPLES and SIM_TRUTH from them). Offline: nothing (the
        replay hands detail and truth over as objects)."""
        if self._closed or not self._threaded:
            return
        n = len(wire)
        rows = self._rows
        rows += self._raw_heads[n] if n < 256 else HEAD.pack(RAW, n)
        rows += wire
        if len(rows) >= MAX_PENDING_BYTES:
            self._put_rows()

    def on_reconfig(self, t_host_ns: int, cfg: object) -> None:
        """Live: the reloaded tuning goes to the logger process in order with the rows, so the
        steps it rebuilds after this point use it too."""
        if self._closed or not self._threaded:
            return
        body = pickle.dumps(cfg, protocol=pickle.HIGHEST_PROTOCOL)
        self._rows += HEAD.pack(CONFIG, len(body))
        self._rows += body
        self._put_rows()

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        if self._closed:
            return
        if self._threaded:
            if self._rows and threading.get_ident() == self._loop_thread:
                self._put_rows()                # e.g. a disconnect: its last estimates now
            with self._events_lock:
                t = t_board_us if t_board_us is not None else self._last_t_us
                if t is None:
                    self._pending_events.append((level, text))
                    return
            self._write(event_record(int(t), _level(level), text))
            return
        self._q.append(("v", t_board_us, level, text))

    def on_truth(self, t_board_us: int, x_true: NDArray[np.float64]) -> None:
        if self._closed:
            return
        if self._threaded:     # live: truth comes from the raw frames (on_raw)
            return
        self._q.append(("t", int(t_board_us), x_true))

    def _flush_pending(self, t: int) -> None:
        """Events logged before any board time get the first one."""
        with self._events_lock:
            ev, self._pending_events = self._pending_events, []
        for lv, tx in ev:
            self._write(event_record(t, _level(lv), tx))

    # -- offline -------------------------------------------------------------------------------

    def _drain(self) -> None:
        """Offline: write everything queued, in the caller's thread."""
        if not self.active or self._rec is None:
            self._q.clear()
            return
        n = len(self._q)
        items = [self._q.popleft() for _ in range(n)]
        if not items:
            return
        try:
            batch = self._batch(items)
        except Exception:  # malformed input must never take the caller down
            log.exception("rerun: could not pack a batch of %d items; dropped", n)
            return
        self._rec.write(batch)

    def _batch(self, items: list[tuple[Any, ...]]) -> Batch:
        """Columns of one drain, in order, so an untimed event gets the board time before it."""
        ests: list[tuple[Estimate, StepDetail | None]] = []
        truth_t: list[int] = []
        truth_x: list[Any] = []
        ev_t: list[int] = []
        ev_l: list[str] = []
        ev_x: list[str] = []
        last_t = self._last_t_us
        for it in items:
            kind = it[0]
            if kind == "e":
                ests.append((it[1], it[2]))
                last_t = int(it[1].t_board_us)
                if self._pending_events:       # connect/handshake before any board time
                    for lv, tx in self._pending_events:
                        ev_t.append(last_t)
                        ev_l.append(_level(lv))
                        ev_x.append(tx)
                    self._pending_events = []
            elif kind == "t":
                truth_t.append(it[1])
                truth_x.append(it[2])
            else:
                t = it[1] if it[1] is not None else last_t
                if t is None:
                    self._pending_events.append((it[2], it[3]))
                else:
                    ev_t.append(int(t))
                    ev_l.append(_level(it[2]))
                    ev_x.append(it[3])
        self._last_t_us = last_t
        est, det = _columns(ests) if ests else (None, None)
        return Batch(est=est, det=det,
                     truth_t_us=np.array(truth_t, dtype=np.int64) if truth_t else None,
                     truth_x=np.array(truth_x, dtype=float) if truth_x else None,
                     ev_t_us=ev_t, ev_level=ev_l, ev_text=ev_x)

    # -- shutdown ------------------------------------------------------------------------------

    @property
    def queued(self) -> int:
        """Offline: items not written yet (live items are in the ring at once)."""
        return len(self._q)

    def close(self) -> None:
        """Send what is left, then finish the file (footer) and stop server and viewers."""
        if self._proc is None and self._rec is None:
            self._closed = True
            return
        self._closed = True
        if not self.active:
            if self._proc is not None:
                self._proc.close()
                self._proc = None
            self._rec = None
            return
        self._drain()        # offline mode
        if self._proc is not None and not self._proc.dead:
            self._put_rows()
        if self._proc is not None and not self._proc.dead and (self._backlog or self._ev_queue):
            self._drain_backlog()   # before anything else goes into the pipe
        if self._pending_events:
            ev, self._pending_events = self._pending_events, []
            t = self._last_t_us or 0
            b = Batch(ev_t_us=[t] * len(ev), ev_level=[_level(lv) for lv, _ in ev],
                      ev_text=[tx for _, tx in ev])
            if self._proc is not None:
                self._proc.send(("batch", b))
            else:
                self._rec.write(b)
        if self._proc is not None:
            self._proc.close()
            rows = self._proc.rows_written
            if self._dropped:
                log.warning("rerun: %d records were dropped in all (the logger process fell "
                            "behind)", self._dropped)
        else:
            rows = self._rec.close()
        self._proc = self._rec = None
        log.info("rerun: closed after %d estimates", rows)


def _level(level: str) -> str:
    lv = level.upper()
    if lv == "WARNING":
        return "WARN"
    return lv if lv in LEVELS else "INFO"


def _columns(ests: list[tuple[Estimate, StepDetail | None]]
             ) -> tuple[EstimateColumns, DetailColumns | None]:
    """Stack a batch of Estimates and their details into columns (None: no detail at that
    step; no detail columns when no step has one)."""
    e = [a for a, _ in ests]
    n = len(e)
    cols = EstimateColumns(
        t_us=np.fromiter((a.t_board_us for a in e), dtype=np.int64, count=n),
        x=np.stack([a.x for a in e]), P=np.stack([a.P for a in e]),
        nis=np.fromiter((a.nis for a in e), dtype=float, count=n),
        n_used=np.fromiter((a.n_used for a in e), dtype=np.int64, count=n),
        health=np.fromiter((int(a.health) for a in e), dtype=np.int64, count=n),
        flags=np.fromiter((int(a.flags) for a in e), dtype=np.int64, count=n),
        track=np.fromiter((int(a.track) for a in e), dtype=np.int64, count=n))
    d = [x for _, x in ests]
    if all(x is None for x in d):         # a sink without detail
        return cols, None
    m = next(len(x.status) for x in d if x is not None)
    nan, zero = [math.nan] * m, [0] * m
    full = [x is not None for x in d]
    det = DetailColumns.from_status(
        [zero if x is None else x.counts for x in d],
        [zero if x is None else x.gain_idx for x in d],
        [nan if x is None else x.signal for x in d],
        [nan if x is None else x.h_pred for x in d],
        [nan if x is None else x.innovation for x in d],
        [zero if x is None else x.status for x in d],
        [math.nan if x is None else x.loop_us for x in d], full=full)
    return cols, det
