"""The rerun sink: live inspection of the daemon in the rerun viewer, recorded to an .rrd file.

Hot path: :meth:`RerunSink.on_estimate` packs the estimate (and its step detail) into one
fixed-size row of a preallocated buffer with a precompiled ``struct.Struct.pack_into`` (~2 µs;
truth likewise, events into a list). A feeder thread wakes every ``batch_period_ms`` (50 ms by
default) and does only O(1) Python work: it takes the filled rows as one ``bytes`` copy and
writes them with one pipe write to the **rerun logger process**
(:mod:`psn_daemon.viz.logger_proc`), which reads them back as columns (``np.frombuffer``) and
logs one ``send_columns`` per entity into the .rrd file and the gRPC server. No per-estimate
Python loop runs outside the hook, so the feeder never holds the GIL the loop needs for more
than a few µs. rerun never runs in the daemon's process, so it can't hold the GIL the
1 kHz loop needs. :meth:`close` drains the deque completely and waits for the file's footer.

Outputs (see :class:`psn_daemon.config.rerun.RerunConfig` and README.md § Live inspection in rerun):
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
import struct
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.rerun import RerunConfig, add_rerun_arguments, add_rrd_argument, settings_from
from psn_daemon.config.types import PsnConfig
from psn_daemon.messages import Estimate
from psn_daemon.model.measurement import SensorArray
from psn_daemon.sinks.base import Sink, StepDetail
from psn_daemon.viz.batch import (
    TRUTH_FORMAT,
    Batch,
    DetailColumns,
    EstimateColumns,
    OpenInfo,
    RrdWriteError,
    ViewScales,
    row_format,
)

log = logging.getLogger(__name__)

#: Backlog the deque (offline) or the row buffers (live) hold, in items; beyond it, live items
#: are dropped (and counted).
MAX_BACKLOG = 20_000
#: The feeder packs at most this many queued items at a time (then yields the GIL).
SLICE = 12
#: Offline mode writes every this many estimates.
OFFLINE_BATCH = 200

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

    def __init__(self, settings: RerunConfig, cfg: PsnConfig, *, recording_id: str | None = None,
                 threaded: bool = True, derive: frozenset[str] = frozenset({"gain", "gated"}),
                 announce: Callable[[str], None] | None = None) -> None:
        self.settings = settings
        self.wants_detail = settings.detail
        self.problems: list[str] = []    # every setting that could not be honoured, in words
        self.info = OpenInfo()
        self._announce = announce or (lambda line: print(line, file=sys.stderr, flush=True))
        self._threaded = threaded
        self._q: collections.deque[tuple[Any, ...]] = collections.deque(
            maxlen=MAX_BACKLOG if threaded else None)
        self._n_in = 0
        self._n_out = 0
        self._n_dropped_reported = 0
        self._last_t_us: int | None = None
        self._pending_events: list[tuple[str, str]] = []   # events before the first board time
        self._closed = False
        self._thread: threading.Thread | None = None
        self.arr = SensorArray.from_config(cfg)
        self._lock = threading.Lock()
        rid = recording_id or str(uuid.uuid4())
        scales = ViewScales.from_config(cfg.filter.rate_hz, cfg.r_diag())
        self._proc: Any = None
        self._rec: Any = None
        self.active = True
        self._ready = threading.Event()
        if threaded:
            from psn_daemon.viz.logger_proc import LoggerProcess

            self._proc = LoggerProcess(settings, self.arr, rid, derive, scales)
            self._proc.on_problem = self.problems.append
            self._proc.on_ready = self._on_ready
            try:
                self._proc.start()
            except OSError as exc:
                log.error("rerun: cannot start the logger process (%s); the daemon runs without "
                          "rerun", exc)
                self.problems.append(str(exc))
                self.active = False
                self._proc = None
                self._ready.set()
                return
            self._init_rows()
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._run, name="rerun-feeder", daemon=True)
            self._thread.start()
        else:
            from psn_daemon.viz.recording import Recording

            self._rec = Recording(settings, self.arr, recording_id=rid, derive=derive, scales=scales)
            self._on_ready(self._rec.info)

    def _init_rows(self) -> None:
        """The live path's preallocated row buffers (see the module docstring)."""
        m = self.arr.m
        self._detail = bool(self.wants_detail)
        self._row = struct.Struct(row_format(m, self._detail))
        self._pack = self._row.pack_into
        self._ebuf = bytearray(self._row.size * MAX_BACKLOG)
        self._emv = memoryview(self._ebuf)
        self._ne = 0
        self._trow = struct.Struct(TRUTH_FORMAT)
        self._tbuf = bytearray(self._trow.size * MAX_BACKLOG)
        self._tmv = memoryview(self._tbuf)
        self._nt = 0
        self._ev: tuple[list[int], list[str], list[str]] = ([], [], [])
        self._dropped = 0
        # Filler for an estimate without detail in a detail row (flag False: the block's detail
        # columns are then left out, as before).
        self._no_detail = (False, 0.0, *([0] * (2 * m)), *([0.0] * (3 * m)), *([0] * m))

    def _on_ready(self, info: OpenInfo | None) -> None:
        """The outputs are open (or not): announce them. Runs once, in whatever thread."""
        if info is None:
            info = OpenInfo(problems=["the rerun logger process died at start-up"])
        self.info = info
        self.problems.extend(info.problems)
        if not info.active:
            self.active = False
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
    def reserved_cpus(self) -> set[int]:
        """The CPUs the logger process is pinned to (empty: not pinned)."""
        cpus = self._proc.cpus if self._proc is not None else None
        return set(cpus or ())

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
        """Live: pack one row (a few µs). Offline: enqueue (the Estimate and StepDetail are
        frozen with owned arrays, so no copy)."""
        if self._closed:
            return
        if self._threaded:
            t = int(est.t_board_us)
            with self._lock:
                n = self._ne
                if n >= MAX_BACKLOG:
                    self._dropped += 1
                    return
                if self._detail:
                    if detail is not None:
                        self._pack(self._ebuf, n * self._row.size, t, est.nis, est.n_used,
                                   est.health, est.flags, *est.x.tolist(), *est.P.ravel().tolist(),
                                   True, detail.loop_us, *detail.counts, *detail.gain_idx,
                                   *detail.signal, *detail.h_pred, *detail.innovation,
                                   *detail.status)
                    else:
                        self._pack(self._ebuf, n * self._row.size, t, est.nis, est.n_used,
                                   est.health, est.flags, *est.x.tolist(), *est.P.ravel().tolist(),
                                   *self._no_detail)
                else:
                    self._pack(self._ebuf, n * self._row.size, t, est.nis, est.n_used,
                               est.health, est.flags, *est.x.tolist(), *est.P.ravel().tolist())
                self._ne = n + 1
                self._last_t_us = t
                if self._pending_events:       # connect/handshake before any board time
                    ev_t, ev_l, ev_x = self._ev
                    for lv, tx in self._pending_events:
                        ev_t.append(t)
                        ev_l.append(_level(lv))
                        ev_x.append(tx)
                    self._pending_events = []
            self._n_in += 1
            return
        self._q.append(("e", est, detail))
        self._n_in += 1
        if not self._threaded and len(self._q) >= OFFLINE_BATCH:
            self._drain()

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        if self._closed:
            return
        if self._threaded:
            with self._lock:
                t = t_board_us if t_board_us is not None else self._last_t_us
                if t is None:
                    self._pending_events.append((level, text))
                else:
                    ev_t, ev_l, ev_x = self._ev
                    ev_t.append(int(t))
                    ev_l.append(_level(level))
                    ev_x.append(text)
            self._n_in += 1
            return
        self._q.append(("v", t_board_us, level, text))
        self._n_in += 1

    def on_truth(self, t_board_us: int, x_true: NDArray[np.float64]) -> None:
        if self._closed:
            return
        if self._threaded:
            with self._lock:
                n = self._nt
                if n >= MAX_BACKLOG:
                    self._dropped += 1
                    return
                self._trow.pack_into(self._tbuf, n * self._trow.size, int(t_board_us),
                                     *np.asarray(x_true, dtype=float).ravel()[:5].tolist())
                self._nt = n + 1
            self._n_in += 1
            return
        self._q.append(("t", int(t_board_us), x_true))
        self._n_in += 1

    # -- feeder --------------------------------------------------------------------------------

    def _run(self) -> None:
        period = self.settings.batch_period_ms * 1e-3
        self._ready.wait()
        if not self.active:        # nothing to write to: stop queueing
            self._closed = True
            self._q.clear()
            return
        while True:
            stopping = self._stop.wait(period)   # read BEFORE draining: the last drain is complete
            self._ship()
            if stopping:
                break

    def _ship(self) -> None:
        """Live: hand the filled rows to the logger process: one copy under the lock, one pipe
        write (which releases the GIL); no per-row Python work here."""
        with self._lock:
            ne, nt = self._ne, self._nt
            est = self._emv[:ne * self._row.size].tobytes() if ne else b""
            truth = self._tmv[:nt * self._trow.size].tobytes() if nt else b""
            ev = self._ev
            self._ne = self._nt = 0
            if ev[0]:
                self._ev = ([], [], [])
            dropped = self._dropped
        if dropped > self._n_dropped_reported:
            log.warning("rerun: the logger fell behind; %d items dropped (%d in all)",
                        dropped - self._n_dropped_reported, dropped)
            self._n_dropped_reported = dropped
        if not (ne or nt or ev[0]) or not self.active or self._proc is None:
            return
        self._n_out += ne + nt + len(ev[0])
        self._proc.send_rows(self._detail, est, truth, *ev)

    def _drain(self) -> None:
        if not self.active:
            self._q.clear()
            return
        n = len(self._q)
        items = [self._q.popleft() for _ in range(n)]
        self._n_out += n
        dropped = self._n_in - self._n_out - len(self._q)
        if not self._threaded and dropped > self._n_dropped_reported:
            log.warning("rerun: the logger fell behind; %d queued items dropped (%d in all)",
                        dropped - self._n_dropped_reported, dropped)
            self._n_dropped_reported = dropped
        if not items:
            return
        # Pack and ship in slices, letting go of the GIL between them (sleep(0)), so the loop
        # never waits on the feeder for more than one slice (~50 µs).
        step = SLICE if self._proc is not None else n
        for i in range(0, n, step):
            try:
                batch = self._batch(items[i:i + step])
            except Exception:  # malformed input must never take the daemon down
                log.exception("rerun: could not pack a batch of %d items; dropped", n)
                continue
            if self._proc is not None:
                self._proc.send(batch, last=i + step >= n)
                time.sleep(0)
            else:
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
        if self._threaded and self._thread is not None:
            return self._ne + self._nt + len(self._ev[0])
        return len(self._q)

    def close(self) -> None:
        """Drain everything queued, then finish the file (footer) and stop server and viewers."""
        if self._closed and self._thread is None and self._proc is None and self._rec is None:
            return
        self._closed = True
        if not self.active:
            if self._proc is not None:
                self._proc.close()
                self._proc = None
            self._thread = None
            self._rec = None
            return
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=30.0)
            if self._thread.is_alive():
                log.error("rerun: feeder thread did not finish within 30 s")
            self._ship()     # anything left by a stuck thread
        self._drain()        # offline mode, or anything left by a stuck thread
        if self._pending_events:
            ev, self._pending_events = self._pending_events, []
            t = self._last_t_us or 0
            b = Batch(ev_t_us=[t] * len(ev), ev_level=[_level(lv) for lv, _ in ev],
                      ev_text=[tx for _, tx in ev])
            if self._proc is not None:
                self._proc.send(b)
            else:
                self._rec.write(b)
        if self._proc is not None:
            self._proc.close()
            rows = self._proc.rows_written
        else:
            rows = self._rec.close()
        self._proc = self._rec = None
        self._thread = None
        log.info("rerun: closed after %d estimates", rows)


def _level(level: str) -> str:
    lv = level.upper()
    if lv == "WARNING":
        return "WARN"
    return lv if lv in ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL") else "INFO"


def _columns(ests: list[tuple[Estimate, StepDetail | None]]
             ) -> tuple[EstimateColumns, DetailColumns | None]:
    """Stack a batch of Estimates (and their details, if all have one) into columns."""
    e = [a for a, _ in ests]
    n = len(e)
    cols = EstimateColumns(
        t_us=np.fromiter((a.t_board_us for a in e), dtype=np.int64, count=n),
        x=np.stack([a.x for a in e]), P=np.stack([a.P for a in e]),
        nis=np.fromiter((a.nis for a in e), dtype=float, count=n),
        n_used=np.fromiter((a.n_used for a in e), dtype=np.int64, count=n),
        health=np.fromiter((int(a.health) for a in e), dtype=np.int64, count=n),
        flags=np.fromiter((int(a.flags) for a in e), dtype=np.int64, count=n))
    d = [x for _, x in ests if x is not None]
    if len(d) != n:
        return cols, None
    det = DetailColumns.from_status(
        [x.counts for x in d], [x.gain_idx for x in d], [x.signal for x in d],
        [x.h_pred for x in d], [x.innovation for x in d], [x.status for x in d],
        [x.loop_us for x in d])
    return cols, det
