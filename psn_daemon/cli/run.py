"""``psn-daemon run --config C (--port P | --sim SCENARIO)``: the daemon.

Opens the board's port, handshakes, and streams estimates to the sinks until SIGTERM/SIGINT
(exit 0 after STOP to the board and the sinks flushed); SIGHUP reloads the filter tuning.
``--sim SCENARIO`` starts the simulated board on a pty in a child process (``psn-daemon sim``)
and connects to it through exactly the same path as a real port. With a TTY on stdout a
one-line status is kept up to date twice a second; otherwise a status line is printed every few
seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from psn_daemon.errors import ConfigError

log = logging.getLogger(__name__)

HELP = "run the daemon: read the board, estimate, publish to the sinks (or --sim a board)"

#: without a TTY, one status line per this many seconds
PLAIN_STATUS_PERIOD_S = 5.0

#: environment variables that size the native thread pools of BLAS/OpenMP libraries
THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
#: (getter, setter) symbol pairs of OpenBLAS builds: numpy's and scipy's wheels each bundle one
_OPENBLAS_SYMBOLS = (
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("openblas_get_num_threads", "openblas_set_num_threads"),
)


def single_thread_blas() -> dict[str, int]:
    """Run BLAS/OpenMP on the calling thread only, for this process; returns, per OpenBLAS
    library loaded, its thread count afterwards.

    Why: the loop's numpy calls are tiny (5×5 covariances; at most 64×64 for the 64-sensor
    filter) and cannot gain from threads; a BLAS that handed them to worker threads would make
    each call wait for a worker to be scheduled, on a 2-core host whose other core is busy with
    the board, the controller or other jobs, and spinning workers cost CPU. One thread makes
    every call run to completion where it was made (docs/daemon.md § What happens on start-up).

    The environment variables (:data:`THREAD_ENV`, unless the user set them) reach libraries
    loaded from now on and child processes; OpenBLAS copies already loaded (by anything the
    process imported before) are switched through their ``*_set_num_threads`` entry points, to
    ``OPENBLAS_NUM_THREADS``.
    """
    import ctypes  # here: the command-line parser imports this module for --help

    for var in THREAD_ENV:
        os.environ.setdefault(var, "1")
    env = os.environ["OPENBLAS_NUM_THREADS"].strip()
    want = int(env) if env.isdigit() and int(env) > 0 else 1
    out: dict[str, int] = {}
    try:
        with open("/proc/self/maps") as f:
            fields = [line.split() for line in f]
    except OSError:  # not Linux: the environment variables are all we can do
        return out
    paths = sorted({fl[5] for fl in fields if len(fl) >= 6 and "openblas" in fl[5].lower()})
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in _OPENBLAS_SYMBOLS:
            getter, setter = getattr(lib, get, None), getattr(lib, put, None)
            if getter is not None and setter is not None:
                setter.argtypes = (ctypes.c_int,)
                setter(want)
                out[path] = int(getter())
                break
    if out:
        log.debug("BLAS threads: %s", out)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    from psn_daemon.daemon.socket_paths import default_socket_path
    from psn_daemon.sinks.registry import add_sink_arguments

    p.add_argument("--config", "-c", required=True, type=Path, help="psn config YAML")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--port", "-p", default=None,
                     help="serial device or pyserial URL of the board (default: board.port)")
    src.add_argument("--sim", metavar="SCENARIO", type=Path, default=None,
                     help="start the simulated board on a pty with this scenario and use it")
    p.add_argument("--wait-for-port", action="store_true",
                   help="if another process holds the port at start-up, wait for it (retried "
                        "with backoff) instead of exiting with status 2")
    p.add_argument("--sim-fast", action="store_true",
                   help="with --sim: pace the simulation by the daemon's reading speed")
    p.add_argument("--sim-link", default=None, metavar="PATH",
                   help="with --sim: keep a symlink to the board's pty at PATH")
    p.add_argument("--sim-keep-running", action="store_true",
                   help="with --sim: keep running after the scenario's duration_s (default: stop "
                        "cleanly when the scenario is complete)")
    p.add_argument("--status-socket", default=None, metavar="PATH",
                   help=f"Unix socket for `psn-daemon status` (default: {default_socket_path()}); "
                        "'none' disables it")
    p.add_argument("--status-group", default=None, metavar="GROUP",
                   help="group that may read the status socket (mode 0660; default: only the "
                        "daemon's user, mode 0600)")
    p.add_argument("--sinks", default=None, metavar="NAMES",
                   help="comma-separated sinks to consider (default: every registered sink; "
                        "each starts only if its config enables it)")
    p.add_argument("--status-line", choices=("auto", "tty", "plain", "off"), default="auto",
                   help="live status: carriage-return updated (tty), a line every "
                        f"{PLAIN_STATUS_PERIOD_S:g} s (plain), or none; auto picks by stdout")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop cleanly after S seconds (as on SIGTERM)")
    add_sink_arguments(p)


def format_status(doc: dict[str, Any]) -> str:
    """The one-line live status from a :meth:`Daemon.snapshot` document."""
    parts = [f"{doc['health']:<5}", f"{doc['link']:<9}",
             f"{doc['rates']['estimates_hz']:6.0f} est/s"]
    est = doc.get("estimate")
    c = doc["counters"]
    if est is not None:
        x = est["x"]
        nis = est["nis"]
        track = est.get("track")
        if track is not None:
            parts.append(f"{track:<9} {est['track_age_s']:7.2f} s")
        if track == "NO_OBJECT" or not math.isfinite(x[2]):
            parts.append(f"{'no state':<36}")
        else:
            parts.append(f"q1 {x[0]:+7.2f} q2 {x[2]:7.2f} mm lam {x[4]:.3f}"
                         + (" (last lock)" if track == "LOST" else ""))
        tr = doc.get("track") or {}
        cls, size = tr.get("object_class"), tr.get("size")
        if cls not in (None, "UNKNOWN") and size is not None and math.isfinite(size):
            # the recognised object: a cylinder's radius, a surface's orientation
            parts.append(f"{cls} r {size:.1f} mm" if cls == "CYLINDER"
                         else f"{cls} {math.degrees(size):+.1f} deg")
        nis_avg = c["nis_avg"]
        parts.append(f"NIS {nis_avg:5.2f}/{c['dof_avg']:.1f}" if math.isfinite(nis_avg)
                     else f"NIS {nis:5.2f}")
    parts.append(f"crc {c['crc_errors']} lost {c['lost_frames']} reinit {c['reinits']} "
                 f"reacq {c.get('reacquisitions', 0)}")
    lp = doc["loop_us"]
    if math.isfinite(lp["p50"]):
        parts.append(f"loop {lp['p50']:.0f}/{lp['p99']:.0f} µs")
    if doc["reasons"] and doc["health"] != "OK":
        parts.append("; ".join(doc["reasons"]))
    return " | ".join(parts)


class StatusPrinter:
    """Prints :func:`format_status`: rewritten in place on a TTY, else every few seconds."""

    def __init__(self, out: TextIO, tty: bool, period_s: float = PLAIN_STATUS_PERIOD_S) -> None:
        self.out = out
        self.tty = tty
        self.period_s = period_s
        self._next = 0.0
        self._width = 0
        self._dirty = False

    def __call__(self, doc: dict[str, Any]) -> None:
        line = format_status(doc)
        if self.tty:
            pad = max(0, self._width - len(line))
            self._width = len(line)
            self.out.write("\r" + line + " " * pad)
            self._dirty = True
        else:
            now = time.monotonic()
            if now < self._next:
                return
            self._next = now + self.period_s
            self.out.write(line + "\n")
        self.out.flush()

    def close(self) -> None:
        if self._dirty:
            self.out.write("\n")
            self.out.flush()
            self._dirty = False


def run(args: argparse.Namespace) -> int:
    single_thread_blas()  # before any numpy work of the daemon; see its docstring
    from psn_daemon.config import load_config
    from psn_daemon.config.board import board_config
    from psn_daemon.daemon.runner import Daemon
    from psn_daemon.daemon.socket_paths import default_socket_path
    from psn_daemon.sinks.registry import build_sinks, close_sinks

    cfg = load_config(args.config)
    board = board_config(cfg)
    sim = None
    if args.sim is not None:
        from psn_daemon.sim.process import SimBoardProcess

        # The board simulates the scenario's own world (its `config:`), not ours: the daemon must
        # not be able to tell it from a real board, mismatches included; and it runs in its own
        # process, as a real board is another device (in this one its thread delays the loop).
        sim = SimBoardProcess(args.sim, fast=args.sim_fast, link=args.sim_link).start()
        port = sim.port
        log.info("simulated board (%s) on %s", args.sim, port)
    else:
        port = args.port or board.port
        if not port:
            raise ConfigError("no board port: give --port, --sim, or board.port in the config",
                              path=str(args.config), key="board.port")
    sock = args.status_socket or default_socket_path()
    if sock.lower() == "none":
        sock = None
    mode = args.status_line
    if mode == "auto":
        mode = "tty" if sys.stdout.isatty() else "plain"
    printer = StatusPrinter(sys.stdout, tty=mode == "tty") if mode != "off" else None
    names = [n.strip() for n in args.sinks.split(",") if n.strip()] if args.sinks is not None \
        else None
    # -- rerun: --rrd/--rerun-serve/--web-viewer start `psn-daemon view` as a child, subscribed
    # to this daemon's Zenoh session (on for it) before the loop starts --
    from psn_daemon.view.child import start_for_daemon, with_zenoh_for_view
    cfg = with_zenoh_for_view(cfg, args)
    view = None
    try:
        sinks = build_sinks(cfg, args, names)
        view = start_for_daemon(cfg, args, args.config, sinks)
        stop_when = (_finished(sim) if sim is not None and not args.sim_keep_running
                     else None)
        daemon = Daemon(cfg, port, sinks=sinks, config_path=args.config, status_socket=sock,
                        status_group=args.status_group, on_status=printer,
                        wait_for_port=args.wait_for_port, stop_when=stop_when)
    except BaseException:
        if sim is not None:
            sim.stop()
        if "sinks" in locals():
            close_sinks(sinks)
        if view is not None:  # -- rerun --
            view.stop()
        raise
    if args.duration is not None:
        daemon.on_status = _with_deadline(printer, args.duration, daemon.request_stop)
    old = _install_signals(daemon)
    try:
        return daemon.run()
    finally:
        _restore_signals(old)
        if printer is not None:
            printer.close()
        if sim is not None:
            sim.stop()
        if view is not None:  # -- rerun: after the sinks, so the view has everything --
            view.stop()


def _with_deadline(printer: StatusPrinter | None, duration_s: float | None,
                   stop: Callable[[], None]) -> Callable[[dict[str, Any]], None] | None:
    if duration_s is None:
        return printer
    end = time.monotonic() + duration_s

    def on_status(doc: dict[str, Any]) -> None:
        if printer is not None:
            printer(doc)
        if time.monotonic() >= end:
            stop()

    return on_status


def _finished(sim: Any) -> Callable[[], bool]:
    """The daemon's ``stop_when`` for ``--sim``: the scenario has been streamed (checked at
    every 10 Hz tick, before the daemon would restart the board it finds stopped)."""
    def done() -> bool:
        if sim.finished.is_set():
            log.info("scenario complete; stopping")
            return True
        return False

    return done


_Handler = Callable[[int, FrameType | None], Any] | int | None


def _install_signals(daemon: Any) -> dict[int, _Handler]:
    """SIGTERM/SIGINT stop, SIGHUP reloads; the handlers only set flags the loop polls."""
    def stop(signum: int, frame: FrameType | None) -> None:
        daemon.request_stop()

    def reload(signum: int, frame: FrameType | None) -> None:
        daemon.request_reload()

    old: dict[int, _Handler] = {}
    for sig, h in ((signal.SIGTERM, stop), (signal.SIGINT, stop), (signal.SIGHUP, reload)):
        # ValueError: not the main thread (embedded use); the caller stops the daemon then.
        with contextlib.suppress(ValueError):
            old[sig] = signal.signal(sig, h)
    return old


def _restore_signals(old: dict[int, _Handler]) -> None:
    for sig, h in old.items():
        signal.signal(sig, h if h is not None else signal.SIG_DFL)
