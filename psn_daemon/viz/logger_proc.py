"""The rerun logger process: owns the :class:`~psn_daemon.viz.recording.Recording` (file, gRPC
server, viewers) on behalf of the daemon, fed through a pipe.

Why a process: rerun's Python-side work (building arrow arrays for ~20 entities every 50 ms)
holds the GIL for milliseconds at a time, and a thread in the daemon would make the 1 kHz loop
wait for it. In its own process it has its own GIL.

Why no feeder thread in the daemon: the loop's hook packs each row into a shared-memory ring
(:class:`psn_daemon.viz.ring.ShmRing`: a ``memcpy``, no system call; while the ring is full rows
wait in a bounded backlog, beyond it they are dropped and counted:
:mod:`psn_daemon.sinks.rerun_sink`). A feeder thread that shipped blocks would hold the GIL
each time, and whenever the OS preempted it there the loop would wait for it; a pipe write per
batch of rows is a system call in the loop (docs/live-view.md § How it stays off the real-time
loop). The batching happens here instead: a reader thread waits for the pipe's records, and
every ``batch_period_ms`` the main thread takes the ring's rows, turns what arrived into
columns (:func:`psn_daemon.viz.batch.decode_rows`) and logs them in a few calls: one burst of
work per batch period.

Parent → child, records of a 5-byte header ``<BI`` (kind, payload length) and the payload, in
the ring (the loop's records, in its order) or the pipe (events and objects, from any thread):
``RAW`` (one wire segment the loop received), ``EST`` (one estimate's controller datagram),
``CONFIG`` (a pickled :class:`~psn_daemon.config.types.PsnConfig` the loop reloaded its tuning
from), ``EVENT`` (``<qB`` board µs and level index, then UTF-8 text) and ``OBJ`` (a pickle:
``("open", ...)`` first, ``("batch", Batch)``, ``("close",)`` last). The per-sensor detail and
the truth rows are rebuilt here from the ring's records (:mod:`psn_daemon.viz.wire_replay`).
Child → parent: frames of an 8-byte little-endian length and a pickle:
``("ready", OpenInfo)`` once, ``("problem", str)`` later, ``("closed", rows)`` at the end.
The child ignores SIGINT/SIGTERM (the daemon decides when to stop) and finishes the file when
its input ends, so even a daemon killed outright leaves a complete .rrd with its footer.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from typing import Any

log = logging.getLogger(__name__)

_LEN = struct.Struct("<Q")
#: parent → child record header: kind, payload length
HEAD = struct.Struct("<BI")
EST, RAW, EVENT, OBJ, CONFIG = 1, 2, 3, 4, 5
#: event record: board time µs, index into LEVELS; then the text
EVENT_HEAD = struct.Struct("<qB")
LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
#: longest event text sent (bytes of UTF-8), so that an event record stays one atomic write
MAX_EVENT_TEXT = 3000
#: pipe capacity asked for (Linux caps unprivileged processes at /proc/sys/fs/pipe-max-size,
#: 1 MiB by default): room for events while the child starts up or lags, and for the objects
PIPE_SIZE = 1 << 20
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
#: until the main thread takes the ring at its batch period (once the recording is open), the
#: reader thread takes it this often, s
READ_PAUSE_S = 0.01
#: the ring's data bytes: ~2 s of records at 1 kHz (4 sensors: frames and datagrams) while the child starts
#: up or lags, before rows wait in the sink's backlog
RING_BYTES = 1 << 20


def send_frame(fd: int, obj: Any) -> None:
    """Child → parent: one length-prefixed pickle (blocking fd)."""
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    buf = memoryview(_LEN.pack(len(data)) + data)
    while buf:
        n = os.write(fd, buf)
        buf = buf[n:]


def recv_frame(fd: int) -> Any:
    """The next object, or None at end of input."""
    head = _read_exact(fd, _LEN.size)
    if head is None:
        return None
    body = _read_exact(fd, _LEN.unpack(head)[0])
    if body is None:
        return None
    return pickle.loads(body)  # our own parent/child over a private pipe


def _read_exact(fd: int, n: int) -> bytes | None:
    parts: list[bytes] = []
    while n:
        chunk = os.read(fd, min(n, 1 << 20))
        if not chunk:
            return None
        parts.append(chunk)
        n -= len(chunk)
    return b"".join(parts)


def _write_all(fd: int, data: bytes, timeout_s: float) -> None:
    """Write everything to a non-blocking fd, waiting for room; raises TimeoutError."""
    buf = memoryview(data)
    end = time.monotonic() + timeout_s
    while buf:
        try:
            buf = buf[os.write(fd, buf):]
        except BlockingIOError:
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError("the rerun logger process does not read its input") from None
            select.select([], [fd], [], min(left, 0.1))


def record(kind: int, payload: bytes) -> bytes:
    return HEAD.pack(kind, len(payload)) + payload


def event_record(t_us: int, level: str, text: str) -> bytes:
    """One EVENT record (the level must be one of :data:`LEVELS`)."""
    raw = text.encode("utf-8", "replace")[:MAX_EVENT_TEXT]
    return record(EVENT, EVENT_HEAD.pack(int(t_us), LEVELS.index(level)) + raw)


class LoggerProcess:
    """The parent's handle on a logger child. :meth:`start` returns at once; the child needs
    ~1-2 s (Python, numpy, rerun imports) before it has opened its outputs and reports
    ``ready`` (:meth:`wait_ready`). What is written before that waits in the pipe (the child
    reads it from its first moment)."""

    def __init__(self, settings: Any, arr: Any, recording_id: str, derive: frozenset[str],
                 scales: Any = None, cfg: Any = None) -> None:
        self._args = (settings, arr, recording_id, derive, scales, cfg)
        self.info: Any = None
        self.rows_written = 0
        self.dead = False
        self._ready = threading.Event()
        self.on_problem: Any = lambda text: None
        self.on_ready: Any = lambda info: None
        #: called (once, in whatever thread) when the child has gone: the sink stops writing
        self.on_gone: Any = lambda: None
        self._finished = False
        #: the non-blocking write end of the pipe events and objects go to (after :meth:`start`)
        self.fd = -1
        #: the ring the loop's rows go to (after :meth:`start`)
        self.ring: Any = None

    def start(self) -> None:
        c_in_r, p_out_w = os.pipe()      # parent -> child
        p_in_r, c_out_w = os.pipe()      # child -> parent
        with contextlib.suppress(OSError):
            fcntl.fcntl(p_out_w, _F_SETPIPE_SZ, PIPE_SIZE)
        os.set_blocking(p_out_w, False)
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
        cpus = self._cpus()
        from psn_daemon.viz.ring import ShmRing

        ring = None
        try:
            ring = ShmRing.create(RING_BYTES)
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "psn_daemon.viz.logger_proc", str(c_in_r), str(c_out_w),
                 str(logging.getLogger().getEffectiveLevel()),
                 ",".join(map(str, sorted(cpus))) if cpus else "-", str(ring.fd), str(RING_BYTES)],
                pass_fds=(c_in_r, c_out_w, ring.fd), stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, env=env)
        except OSError:
            if ring is not None:
                ring.close()
            for fd in (c_in_r, p_out_w, p_in_r, c_out_w):
                os.close(fd)
            raise
        os.close(c_in_r)
        os.close(c_out_w)
        self.ring = ring
        self.fd, self._r = p_out_w, p_in_r
        self.send(("open", *self._args))
        self._reader = threading.Thread(target=self._read_replies, name="rerun-logger-replies",
                                        daemon=True)
        self._reader.start()

    def _cpus(self) -> set[int] | None:
        """The CPUs to pin the child to (``settings.logger_cpus``), None for no pinning."""
        # Imported here: the child runs this module and must pin itself before numpy loads.
        from psn_daemon.config.rerun import logger_cpu_set

        setting = self._args[0].logger_cpus
        try:
            cpus = logger_cpu_set(setting, os.sched_getaffinity(0))
        except ValueError as exc:
            log.error("rerun: %s; the logger process is not pinned", exc)
            self.on_problem(str(exc))
            return None
        except (AttributeError, OSError):      # no affinity API on this platform
            return None
        if cpus:
            log.info("rerun: logger process pinned to CPU %s (rerun.logger_cpus: %s), off the "
                     "loop's cores", ",".join(map(str, sorted(cpus))),
                     setting if isinstance(setting, str) else list(setting))
        return cpus

    def wait_ready(self, timeout_s: float = 60.0) -> Any:
        """The child's :class:`~psn_daemon.viz.batch.OpenInfo` (None if it never came)."""
        self._ready.wait(timeout_s)
        return self.info

    def _read_replies(self) -> None:
        while True:
            msg = recv_frame(self._r)
            if msg is None:
                break
            if msg[0] == "ready":
                self.info = msg[1]
                self._ready.set()
                self.on_ready(self.info)
            elif msg[0] == "problem":
                self.on_problem(msg[1])
            elif msg[0] == "closed":
                self.rows_written = int(msg[1])
                self._finished = True
        if self._ready.is_set() and not self._finished:
            # The child's output ended without "closed": it has exited (killed, crashed).
            self.gone(OSError(f"exit code {self.proc.wait()}"))
        if not self._ready.is_set():
            self.dead = True
            log.error("rerun: the logger process exited before it was ready (code %s)",
                      self.proc.wait())
            self._ready.set()
            self.on_ready(None)

    def gone(self, exc: OSError) -> None:
        """The pipe broke: the child has exited. Logged once."""
        if not self.dead:
            self.dead = True
            log.error("rerun: the logger process has gone (%s); rerun output stops here", exc)
            self.on_gone()

    def send(self, obj: Any, timeout_s: float = 30.0) -> bool:
        """Ship an object (open, a Batch, close), waiting for room in the pipe (not for the
        loop's use: start-up and shutdown). False once the child has gone."""
        if self.dead:
            return False
        try:
            _write_all(self.fd, record(OBJ, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)),
                       timeout_s)
            return True
        except (OSError, TimeoutError) as exc:
            self.gone(exc if isinstance(exc, OSError) else OSError(str(exc)))
            return False

    def close(self, timeout_s: float = 10.0) -> None:
        """Send ``close`` and wait up to ``timeout_s`` for the child to finish the file. A child
        still busy then (starved of CPU at its idle priority) is left to finish on its own: it
        writes the footer when its input ends, and the daemon's shutdown stays bounded (systemd
        stops it after 10 s)."""
        if not self.dead:
            self.send(("close",), timeout_s=5.0)
        os.close(self.fd)       # the child's end of input: it takes the rest of the ring
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("rerun: the logger process is still writing after %g s; it finishes the "
                        "file on its own (pid %d)", timeout_s, self.proc.pid)
            return
        self._reader.join(timeout=5.0)
        os.close(self._r)
        self.ring.close()


class _Inbox:
    """The child's reader thread: it waits for the pipe's records (events, objects), splits them
    into records and collects them until the main thread takes them (:meth:`take`). The ring's
    rows the main thread takes itself, at its batch period, so that the child's work on the
    loop's rows comes in one burst per batch (:meth:`take`); only until its first take (while
    the recording opens) does the reader thread take them, every :data:`READ_PAUSE_S`. At
    ``close`` or the end of the pipe the whole ring is taken (the parent filled it before)."""

    def __init__(self, fd: int, ring: Any) -> None:
        self.fd = fd
        self.ring = ring
        self.lock = threading.Lock()
        self.arrived = threading.Condition(self.lock)
        self.objects: list[Any] = []
        self.ended = False
        #: rebuilds rows from the loop's records; made from the ``open`` message's config
        self.replay: Any = None
        self._loop_records: list[tuple[int, bytes]] = []   # RAW, EST, CONFIG, in order
        self._ev: tuple[list[int], list[str], list[str]] = ([], [], [])
        self.bad_records = 0
        self._main_takes = False                # set at the main thread's first take
        self.thread = threading.Thread(target=self._run, name="rerun-inbox", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        buf = bytearray()
        while True:
            # A wake-up every 10 ms of a thread of the logger's (as against one per batch
            # period) slows the loop's steps it overlaps (tools/bench_rerun.py); so once the
            # main thread takes the ring, only the pipe wakes this.
            ready = select.select([self.fd], [], [], None if self._main_takes else READ_PAUSE_S)[0]
            chunk = b""
            if ready:
                try:
                    chunk = os.read(self.fd, 1 << 20)
                except OSError:
                    chunk = b""
                if not chunk:
                    break
            buf += chunk
            with self.lock:
                pos = self._split(buf)
                if not self._main_takes:
                    self._take_ring(all_of_it=False)
                self.arrived.notify_all()
            del buf[:pos]
        with self.lock:
            self._take_ring(all_of_it=True)
            self.ended = True
            self.arrived.notify_all()

    def _take_ring(self, all_of_it: bool) -> None:
        """Collect the ring's rows (under the lock): all of them once the parent has stopped
        writing, else those below its head at the previous take (:meth:`ShmRing.take`)."""
        rows = self.ring.take_all() if all_of_it else self.ring.take()
        if self._split(rows) < len(rows):       # the ring holds whole records only
            self.bad_records += 1

    def _split(self, buf: bytes | bytearray) -> int:
        """Collect the whole records at the start of ``buf`` (under the lock); returns the bytes
        used."""
        hs = HEAD.size
        pos = 0
        while len(buf) - pos >= hs:
            kind, n = HEAD.unpack_from(buf, pos)
            if len(buf) - pos - hs < n:
                break
            self._add(kind, bytes(buf[pos + hs:pos + hs + n]))
            pos += hs + n
        return pos

    def _add(self, kind: int, body: bytes) -> None:
        if kind in (EST, RAW, CONFIG):
            self._loop_records.append((kind, body))     # rebuilt at the batch (see ``take``)
        elif kind == EVENT and len(body) >= EVENT_HEAD.size:
            t, lv = EVENT_HEAD.unpack_from(body)
            self._ev[0].append(t)
            self._ev[1].append(LEVELS[lv] if lv < len(LEVELS) else "INFO")
            self._ev[2].append(body[EVENT_HEAD.size:].decode("utf-8", "replace"))
        elif kind == OBJ:
            obj = pickle.loads(body)  # our own parent over a private pipe
            if obj[0] == "open" and self.replay is None:
                self._open_replay(obj)
            self.objects.append(obj)
        else:
            self.bad_records += 1

    def _open_replay(self, obj: tuple[Any, ...]) -> None:
        from psn_daemon.viz.wire_replay import WireReplay

        settings, cfg = obj[1], obj[6]
        self.replay = WireReplay(cfg, detail=settings.detail, detail_rate_hz=settings.detail_rate_hz,
                                 geometry_rate_hz=settings.geometry_rate_hz)

    def _rebuild(self, records: list[tuple[int, bytes]]) -> None:
        """The loop's records through the replay, in order (main thread)."""
        replay = self.replay
        for kind, body in records:
            try:
                if kind == EST:
                    replay.estimate(body)
                elif kind == RAW:
                    replay.raw(body)
                else:
                    replay.reconfig(pickle.loads(body))  # our own parent over a private pipe
            except Exception:
                self.bad_records += 1
                log.debug("rerun: record of kind %d not understood", kind, exc_info=True)

    def wait_object(self) -> Any:
        """The first object (the ``open`` message), or None if the input ended first."""
        with self.lock:
            while not self.objects and not self.ended:
                self.arrived.wait()
            return self.objects.pop(0) if self.objects else None

    def take(self) -> tuple[bytes, bytes, tuple[list[int], list[str], list[str]], list[Any], bool]:
        """Everything collected since the last call: estimate rows, truth rows, events,
        objects, and whether the input has ended (or ``close`` came)."""
        with self.lock:
            self._main_takes = True
            self._take_ring(all_of_it=self.ended or any(o[0] == "close" for o in self.objects))
            ev, objs, ended = self._ev, self.objects, self.ended
            self._ev, self.objects = ([], [], []), []
            records = self._loop_records
            if self.replay is not None:
                self._loop_records = []
        # The replay runs here, in the main thread at the batch period, not as records arrive:
        # the logger's work stays in one burst per batch, beside rerun's own (the same work
        # spread over the 10 ms reads overlaps, and slows, more of the loop's steps).
        if self.replay is None:
            return b"", b"", ev, objs, ended
        self._rebuild(records)
        est, truth = self.replay.take()
        return est, truth, ev, objs, ended


def _background(cpus: set[int] | None) -> str | None:
    """Make this process (and the threads numpy and rerun start later, which inherit both)
    background work, before anything is imported: pinned to ``cpus`` (see
    :func:`psn_daemon.config.rerun.logger_cpu_set`) its threads stay off the cores the loop runs
    on; SCHED_IDLE runs it only on otherwise idle CPU time, so on a busy machine the loop never
    waits for the logger (the logger lags instead; its backlog is bounded and counted). Falls
    back to nice +19 where SCHED_IDLE is not available. Returns a problem to log, or None."""
    problem = None
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (AttributeError, OSError) as exc:
            problem = f"cannot pin the logger process to CPU {sorted(cpus)}: {exc}"
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # type: ignore[attr-defined]
    except (AttributeError, OSError):
        with contextlib.suppress(OSError):
            os.nice(19)
    return problem


def child_main(in_fd: int, out_fd: int, level: int, cpus: set[int] | None, ring_fd: int,
               ring_bytes: int) -> int:
    """The logger process: open the recording; every batch period, log what arrived; finish the
    file at ``close`` or at the end of input."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    problem = _background(cpus)
    from psn_daemon.viz.ring import ShmRing

    # Reading from the first moment: the ring fills only if the child lags.
    inbox = _Inbox(in_fd, ShmRing(ring_fd, ring_bytes))
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if problem:
        log.warning("rerun: %s; it runs unpinned", problem)
    from psn_daemon.viz.batch import Batch, decode_rows, merge
    from psn_daemon.viz.recording import Recording

    msg = inbox.wait_object()
    if msg is None or msg[0] != "open":
        return 2
    _, settings, arr, recording_id, derive, scales, _cfg = msg
    rec = Recording(settings, arr, recording_id=recording_id, derive=derive, scales=scales)
    send_frame(out_fd, ("ready", rec.info))
    if not rec.info.active:
        return 0
    period = settings.batch_period_ms * 1e-3
    errors = 0
    closing = False
    while not closing:
        t_next = time.monotonic() + period
        with inbox.lock:
            while not inbox.ended and not any(o[0] == "close" for o in inbox.objects):
                left = t_next - time.monotonic()
                if left <= 0:
                    break
                inbox.arrived.wait(left)
        est, truth, ev, objs, ended = inbox.take()
        closing = ended or any(o[0] == "close" for o in objs)
        batches: list[Batch] = []
        if est or truth or ev[0]:
            try:
                batches.append(decode_rows(arr.m, settings.detail, est, truth, *ev))
            except Exception:
                log.exception("rerun: could not decode a block of rows; dropped")
        batches += [o[1] for o in objs if o[0] == "batch"]
        if inbox.bad_records:
            log.error("rerun: %d malformed records in the input; dropped", inbox.bad_records)
            inbox.bad_records = 0
        if batches:
            try:
                rec.write(merge(batches))
            except Exception:  # one bad batch must not end the recording
                errors += 1
                if errors <= 5 or errors % 1000 == 0:
                    log.exception("rerun: writing a batch failed (%d failures)", errors)
        for p in rec.check_processes():
            send_frame(out_fd, ("problem", p))
    rows = rec.close()
    with contextlib.suppress(OSError):
        send_frame(out_fd, ("closed", rows))
    return 0


if __name__ == "__main__":
    sys.exit(child_main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]),
                        None if sys.argv[4] == "-" else {int(c) for c in sys.argv[4].split(",")},
                        int(sys.argv[5]), int(sys.argv[6])))
