"""The rerun logger process: owns the :class:`~psn_daemon.viz.recording.Recording` (file, gRPC
server, viewers) on behalf of the daemon, fed with :class:`~psn_daemon.viz.recording.Batch` es
through a pipe.

Why a process: rerun's Python-side work (building arrow arrays for ~25 entities every 25 ms)
holds the GIL for milliseconds at a time, and a thread in the daemon would make the 1 kHz loop
wait for it (measured with tools/bench_e2e.py: e2e median 0.6 → 6 ms with a logger thread).
In its own process it has its own GIL; the daemon only writes blocks of packed rows (bytes) to a
pipe (the write releases the GIL), and this process turns them into columns.

Protocol: frames of an 8-byte little-endian length and a pickle, both ways, over two pipe fds
passed on the command line. Parent → child: ``("rows", detail, est_rows, truth_rows, ev_t,
ev_level, ev_text)`` (one block of packed rows, see :func:`psn_daemon.viz.batch.decode_rows`) or
``("batch", Batch, last_slice)`` … ``("close",)``. Child →
parent: ``("ready", OpenInfo)`` once, ``("problem", str)`` later, ``("closed", rows)`` at the end.
The child ignores SIGINT/SIGTERM (the daemon decides when to stop) and finishes the file when
its input ends, so even a daemon killed outright leaves a complete .rrd with its footer.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
from typing import Any

log = logging.getLogger(__name__)

_LEN = struct.Struct("<Q")
#: at most this many slices are merged into one write
MAX_COALESCE = 64


def send_frame(fd: int, obj: Any) -> None:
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


class LoggerProcess:
    """The parent's handle on a logger child. :meth:`start` returns at once; the child needs
    ~1-2 s (Python, numpy, rerun imports) before it has opened its outputs and reports
    ``ready`` (:meth:`wait_ready`). Batches sent before that wait in the pipe."""

    def __init__(self, settings: Any, arr: Any, recording_id: str, derive: frozenset[str],
                 scales: Any = None) -> None:
        self._args = (settings, arr, recording_id, derive, scales)
        self.info: Any = None
        self.rows_written = 0
        self.dead = False
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self.on_problem: Any = lambda text: None
        self.on_ready: Any = lambda info: None
        #: the CPUs the child is pinned to (set by :meth:`start`; None: not pinned)
        self.cpus: set[int] | None = None

    def start(self) -> None:
        c_in_r, p_out_w = os.pipe()      # parent -> child
        p_in_r, c_out_w = os.pipe()      # child -> parent
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
        cpus = self.cpus = self._cpus()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "psn_daemon.viz.logger_proc", str(c_in_r), str(c_out_w),
             str(logging.getLogger().getEffectiveLevel()),
             ",".join(map(str, sorted(cpus))) if cpus else "-"],
            pass_fds=(c_in_r, c_out_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            env=env)
        os.close(c_in_r)
        os.close(c_out_w)
        self._w, self._r = p_out_w, p_in_r
        send_frame(self._w, ("open", *self._args))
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
        if not self._ready.is_set():
            self.dead = True
            log.error("rerun: the logger process exited before it was ready (code %s)",
                      self.proc.wait())
            self._ready.set()
            self.on_ready(None)

    def send(self, batch: Any, last: bool = True) -> bool:
        """Ship a batch (blocks only if the child is >64 KiB behind; the write releases the
        GIL); ``last`` False means more slices of the same drain follow, to be written with it.
        False once the child has gone."""
        if self.dead:
            return False
        try:
            with self._lock:
                send_frame(self._w, ("batch", batch, last))
            return True
        except (BrokenPipeError, OSError) as exc:
            self.dead = True
            log.error("rerun: the logger process has gone (%s); rerun output stops here", exc)
            return False

    def send_rows(self, detail: bool, est: bytes, truth: bytes, ev_t: list[int],
                  ev_level: list[str], ev_text: list[str]) -> bool:
        """Ship one block of packed rows (see :meth:`send`)."""
        if self.dead:
            return False
        try:
            with self._lock:
                send_frame(self._w, ("rows", detail, est, truth, ev_t, ev_level, ev_text))
            return True
        except (BrokenPipeError, OSError) as exc:
            self.dead = True
            log.error("rerun: the logger process has gone (%s); rerun output stops here", exc)
            return False

    def close(self, timeout_s: float = 60.0) -> None:
        if not self.dead:
            with contextlib.suppress(OSError), self._lock:
                send_frame(self._w, ("close",))
        os.close(self._w)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.error("rerun: the logger process did not finish in %g s; killing it", timeout_s)
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=5.0)
        os.close(self._r)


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


def child_main(in_fd: int, out_fd: int, level: int, cpus: set[int] | None = None) -> int:
    """The logger process: open the recording, write batches until ``close`` or end of input."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    problem = _background(cpus)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if problem:
        log.warning("rerun: %s; it runs unpinned", problem)
    from psn_daemon.viz.batch import decode_rows, merge
    from psn_daemon.viz.recording import Recording

    msg = recv_frame(in_fd)
    if msg is None or msg[0] != "open":
        return 2
    _, settings, arr, recording_id, derive, scales = msg
    rec = Recording(settings, arr, recording_id=recording_id, derive=derive, scales=scales)
    send_frame(out_fd, ("ready", rec.info))
    if not rec.info.active:
        return 0
    errors = 0
    closing = False
    while not closing:
        # One drain of the daemon's queue arrives as several slices; write them as one batch
        # (per-call overhead dominates rerun's cost), up to the slice marked last.
        batches = []
        while True:
            msg = recv_frame(in_fd)
            if msg is None or msg[0] == "close":
                closing = True
                break
            if msg[0] == "rows":        # ("rows", detail, est bytes, truth bytes, ev_t, ev_l, ev_x)
                try:
                    batches.append(decode_rows(arr.m, *msg[1:]))
                except Exception:
                    log.exception("rerun: could not decode a block of rows; dropped")
                break
            batches.append(msg[1])
            if msg[2] or len(batches) >= MAX_COALESCE:
                break
        if not batches:
            break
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
                        None if sys.argv[4] == "-" else {int(c) for c in sys.argv[4].split(",")}))
