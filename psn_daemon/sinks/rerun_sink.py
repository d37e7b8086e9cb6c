"""The rerun sink: live inspection of the daemon in the rerun viewer, recorded to an .rrd file.

Hot path: :meth:`RerunSink.on_estimate` and the other hooks only append to a deque (well under a
microsecond). A logger thread drains the deque every ``batch_period_ms`` (25 ms by default) into
one ``send_columns`` per entity, and drains it completely on :meth:`close`. rerun never runs in
the real-time loop's thread.

Outputs (one ``set_sinks`` call, since each sink call in rerun replaces the previous ones):
- an .rrd file (``--rrd PATH``);
- a gRPC server a viewer can attach to at any time, receiving the buffered history
  (``--rerun-serve [PORT]``, loopback unless ``--rerun-bind`` says otherwise), bounded by
  ``server_memory_limit``;
- optionally a native viewer (``--spawn-viewer``; skipped with a log line where there is no
  display) and the web viewer (``--web-viewer PORT``).

Bad settings never stop the estimator: a busy port, an unwritable path or a missing display
each give one clear ERROR/WARNING log line and the sink carries on with what works (or, if
nothing does, the daemon runs without rerun).

Offline (replay): ``RerunSink.offline(path, cfg)`` runs without a thread and writes in the
caller's thread, so a replay faster than real time loses nothing.

Times are board time (µs) on the ``board_time`` timeline; see docs/rerun.md for entities.
"""

from __future__ import annotations

import argparse
import collections
import logging
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from psn_daemon.config.rerun import RerunConfig, add_rerun_arguments, add_rrd_argument, settings_from
from psn_daemon.config.types import PsnConfig
from psn_daemon.messages import Estimate
from psn_daemon.model.measurement import SensorArray
from psn_daemon.sinks.base import Sink, StepDetail
from psn_daemon.viz import geometry, style, viewer
from psn_daemon.viz.blueprint import make_blueprint
from psn_daemon.viz.writer import DetailColumns, EstimateColumns, RerunWriter

log = logging.getLogger(__name__)

#: Backlog the deque holds before the oldest items are dropped (and counted), in items.
MAX_BACKLOG = 20_000
#: Offline mode writes every this many estimates.
OFFLINE_BATCH = 200

__all__ = ["RerunSink", "add_rerun_arguments", "add_rrd_argument", "create", "settings_from"]


def create(cfg: PsnConfig, args: argparse.Namespace | None) -> RerunSink | None:
    """Registry factory: the rerun sink for ``cfg`` and the CLI ``args``, or None when rerun is
    not asked for or nothing it was asked for can work (logged)."""
    try:
        s = settings_from(cfg.sections.get("rerun"), args)
    except ValueError as exc:
        log.error("rerun: %s; running without rerun", exc)
        return None
    if not s.active:
        return None
    sink = RerunSink(s, cfg)
    return sink if sink.active else None


class RerunSink(Sink):
    """Logs every estimate, its step detail, truth and events to rerun, off the real-time loop.

    :param settings: the merged rerun settings.
    :param cfg: the daemon's config (sensor poses, radius) for the gripper view.
    :param recording_id: rerun recording id (default: a new random one).
    :param threaded: False for offline use: no logger thread, writes in the caller's thread.
    :param derive: events derived from the data (see :data:`psn_daemon.viz.writer.ALL_DERIVED`).
    :param announce: where the start-up lines (viewer command, URLs) go; default stderr.
    """

    name = "rerun"
    wants_detail = True

    def __init__(self, settings: RerunConfig, cfg: PsnConfig, *, recording_id: str | None = None,
                 threaded: bool = True, derive: frozenset[str] = frozenset({"gain", "gated"}),
                 announce: Callable[[str], None] | None = None) -> None:
        self.settings = settings
        self.problems: list[str] = []   # every setting that could not be honoured, in words
        self.url: str | None = None     # the gRPC URL viewers connect to
        self.web_url: str | None = None
        self.rrd_path: Path | None = None
        self._announce = announce or (lambda line: print(line, file=sys.stderr, flush=True))
        self._threaded = threaded
        self._q: collections.deque[tuple[Any, ...]] = collections.deque(
            maxlen=MAX_BACKLOG if threaded else None)
        self._n_in = 0
        self._n_out = 0
        self._n_dropped_reported = 0
        self._n_errors = 0
        self._pending_events: list[tuple[str, str]] = []  # events before the first board time
        self._closed = False
        self._viewer_proc: Any = None
        self._web_proc: Any = None
        self._procs_checked = False
        self._t_start = time.monotonic()
        self.arr = SensorArray.from_config(cfg)

        sinks = self._open_sinks()
        self.active = bool(sinks)
        if not self.active:
            log.error("rerun: no output could be opened (%s); the daemon runs without rerun",
                      "; ".join(self.problems) or "nothing configured")
            return
        self.rec = rr.RecordingStream(style.APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4()))
        (xr, yr) = geometry.view_bounds(self.arr, settings.los_length)
        self.blueprint = make_blueprint(self.arr.names, x_range=xr, y_range=yr,
                                        plot_window_s=settings.plot_window_s)
        self.rec.set_sinks(*sinks, default_blueprint=self.blueprint)
        self.writer = RerunWriter(self.rec, self.arr, geometry_rate_hz=settings.geometry_rate_hz,
                                  trail_s=settings.trail_s, los_length=settings.los_length,
                                  derive=derive)
        self.writer.log_static()
        self._warm_up()
        self._start_viewers()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="rerun-logger", daemon=True)
            self._thread.start()

    @classmethod
    def offline(cls, path: str | Path, cfg: PsnConfig, *,
                derive: frozenset[str] = frozenset({"gain", "gated"})) -> RerunSink:
        """A file-only, thread-less sink for replay: every hook writes in the caller's thread."""
        sink = cls(RerunConfig(rrd=str(path)), cfg, threaded=False, derive=derive,
                   announce=lambda line: log.info("%s", line))
        if not sink.active:
            raise OSError(f"cannot write {path}: {'; '.join(sink.problems)}")
        return sink

    # -- set-up --------------------------------------------------------------------------------

    def _problem(self, text: str) -> None:
        self.problems.append(text)
        log.error("rerun: %s", text)

    def _open_sinks(self) -> list[Any]:
        s = self.settings
        sinks: list[Any] = []
        if s.rrd:
            p = Path(s.rrd)
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(p)))
                self.rrd_path = p
            except (OSError, RuntimeError) as exc:
                self._problem(f"cannot record to {p}: {exc}; continuing without the .rrd file")
        if s.needs_server:
            port = s.port
            try:
                if port == 0:
                    port = viewer.free_port(s.bind)
                viewer.check_port_free(s.bind, port)
                sinks.append(rr.GrpcServerSink(bind_ip=s.bind, port=port,
                                               server_memory_limit=s.server_memory_limit))
                self.port = port
                self.url = viewer.grpc_url(viewer.public_host(s.bind), port)
            except OSError as exc:
                self._problem(f"gRPC server: {exc.strerror or exc} (another daemon or viewer on the "
                              f"port? pick one with --rerun-serve PORT); continuing without the "
                              f"live server")
        return sinks

    def _warm_up(self) -> None:
        # The first TimeColumn/Scalars in a process cost ~10 ms: pay that before the loop starts.
        rr.TimeColumn(style.TIMELINE, duration=np.zeros(1, dtype="timedelta64[us]"))
        rr.Scalars.columns(scalars=np.zeros((1, 3)))

    def _start_viewers(self) -> None:
        s = self.settings
        if self.rrd_path is not None:
            self._announce(f"rerun: recording to {self.rrd_path} (open with: rerun {self.rrd_path})")
        if self.url is None:
            if s.spawn_viewer or s.web_viewer_port is not None:
                self._problem("no gRPC server, so no viewer can be started")
            return
        self._announce(f"rerun: live view at {self.url}; attach a viewer with: rerun --connect {self.url}")
        if s.bind != "127.0.0.1" and s.bind != "::1":
            log.warning("rerun: the gRPC server listens on %s, not only on loopback", s.bind)
        if s.spawn_viewer:
            try:
                self._viewer_proc = viewer.spawn_native_viewer(self.url)
                self._announce("rerun: started a native viewer")
            except (viewer.ViewerUnavailableError, OSError) as exc:
                self._problem(f"not starting a viewer: {exc}; the other outputs carry on "
                              f"(attach later with: rerun --connect {self.url})")
        if s.web_viewer_port is not None:
            try:
                self._web_proc = viewer.serve_web_viewer(s.bind, s.web_viewer_port, self.url)
                self.web_url = viewer.web_url(viewer.public_host(s.bind), s.web_viewer_port, self.url)
                self._announce(f"rerun: web viewer at {self.web_url}")
            except (viewer.ViewerUnavailableError, OSError) as exc:
                self._problem(f"web viewer: {exc}; the other outputs carry on")

    # -- hooks (real-time loop thread: enqueue only) -------------------------------------------

    def on_estimate(self, est: Estimate, detail: StepDetail | None = None) -> None:
        """Enqueue; the Estimate and StepDetail are frozen with owned arrays, so no copy."""
        if self._closed:
            return
        self._q.append(("e", est, detail))
        self._n_in += 1
        if not self._threaded and len(self._q) >= OFFLINE_BATCH:
            self._drain()

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        if self._closed:
            return
        self._q.append(("v", t_board_us, level, text))
        self._n_in += 1

    def on_truth(self, t_board_us: int, x_true: NDArray[np.float64]) -> None:
        if self._closed:
            return
        self._q.append(("t", int(t_board_us), np.array(x_true, dtype=float)))
        self._n_in += 1

    # -- logger thread -------------------------------------------------------------------------

    def _run(self) -> None:
        period = self.settings.batch_period_ms * 1e-3
        while True:
            stopping = self._stop.wait(period)   # read BEFORE draining: the last drain is complete
            self._drain()
            self._check_processes()
            if stopping:
                break

    def _drain(self) -> None:
        n = len(self._q)
        items = [self._q.popleft() for _ in range(n)]
        self._n_out += n
        dropped = self._n_in - self._n_out - len(self._q)
        if dropped > self._n_dropped_reported:
            log.warning("rerun: logger fell behind; %d queued items dropped (%d in all)",
                        dropped - self._n_dropped_reported, dropped)
            self._n_dropped_reported = dropped
        if not items:
            return
        try:
            self._write(items)
        except Exception:  # a logging failure must never take the daemon down
            self._n_errors += 1
            if self._n_errors <= 5 or self._n_errors % 1000 == 0:
                log.exception("rerun: writing a batch of %d items failed (%d failures)", n, self._n_errors)

    def _write(self, items: list[tuple[Any, ...]]) -> None:
        ests: list[tuple[Estimate, StepDetail | None]] = []
        truth_t: list[int] = []
        truth_x: list[NDArray[np.float64]] = []
        ev_t: list[int] = []
        ev_l: list[str] = []
        ev_x: list[str] = []
        last_t = self.writer.last_t_us
        for it in items:                  # in order, so an untimed event gets the time before it
            kind = it[0]
            if kind == "e":
                ests.append((it[1], it[2]))
                last_t = it[1].t_board_us
                if self._pending_events:
                    self._flush_pending(int(last_t))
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
        if ests:
            cols, det = _columns(ests, self.arr.m)
            self.writer.write(cols, det)
        if truth_t:
            self.writer.write_truth(np.array(truth_t, dtype=np.int64), np.stack(truth_x))
        self.writer.write_events(ev_t, ev_l, ev_x)

    def _flush_pending(self, t_us: int) -> None:
        """Events that came before any board time (connect, handshake) get the first one."""
        ev, self._pending_events = self._pending_events, []
        self.writer.write_events([t_us] * len(ev), [_level(lv) for lv, _ in ev], [tx for _, tx in ev])

    def _check_processes(self) -> None:
        """Report a viewer process that died soon after start (checked once, after ~3 s)."""
        if self._procs_checked or time.monotonic() - self._t_start < 3.0:
            return
        self._procs_checked = True
        for what, proc in (("native viewer", self._viewer_proc), ("web viewer", self._web_proc)):
            if proc is not None and proc.poll() is not None:
                self._problem(f"the {what} exited at once with code {proc.returncode}")

    # -- shutdown ------------------------------------------------------------------------------

    @property
    def queued(self) -> int:
        return len(self._q)

    def close(self) -> None:
        """Drain everything queued, write the file footer, stop the server and the web viewer."""
        if self._closed or not self.active:
            self._closed = True
            return
        self._closed = True
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=30.0)
            if self._thread.is_alive():
                log.error("rerun: logger thread did not finish within 30 s")
        self._drain()        # offline mode, or anything left by a stuck thread
        if self._pending_events:
            self._flush_pending(self.writer.last_t_us or 0)
        try:
            self.rec.flush(timeout_sec=10.0)
        except Exception as exc:
            log.error("rerun: flush failed: %s", exc)
        self.rec.disconnect()   # writes the .rrd footer and stops the gRPC server
        viewer.stop_process(self._web_proc)
        log.info("rerun: closed after %d estimates (%d write failures)",
                 self.writer.rows_written, self._n_errors)


def _level(level: str) -> str:
    lv = level.upper()
    return lv if lv in ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL") else (
        "WARN" if lv == "WARNING" else "INFO")


def _columns(ests: list[tuple[Estimate, StepDetail | None]], m: int
             ) -> tuple[EstimateColumns, DetailColumns | None]:
    """Stack a batch of Estimates (and their details, if all have one) into columns."""
    e = [a for a, _ in ests]
    cols = EstimateColumns(
        t_us=np.fromiter((a.t_board_us for a in e), dtype=np.int64, count=len(e)),
        x=np.stack([a.x for a in e]), P=np.stack([a.P for a in e]),
        nis=np.fromiter((a.nis for a in e), dtype=float, count=len(e)),
        n_used=np.fromiter((a.n_used for a in e), dtype=np.int64, count=len(e)),
        health=np.fromiter((int(a.health) for a in e), dtype=np.int64, count=len(e)),
        flags=np.fromiter((int(a.flags) for a in e), dtype=np.int64, count=len(e)))
    dets = [d for _, d in ests]
    if any(d is None for d in dets):
        return cols, None
    d = [x for x in dets if x is not None]
    det = DetailColumns(
        counts=np.stack([x.counts for x in d]), gain_idx=np.stack([x.gain_idx for x in d]),
        signal=np.stack([x.signal for x in d]), h_pred=np.stack([x.h_pred for x in d]),
        innovation=np.stack([x.innovation for x in d]), used=np.stack([x.used for x in d]),
        out_of_model=np.stack([x.out_of_model for x in d]), gated=np.stack([x.gated for x in d]),
        loop_us=np.fromiter((x.loop_us for x in d), dtype=float, count=len(d)))
    return cols, det
