"""``psn-daemon view``: the rerun view of running daemons, as its own process.

Subscribes to what the daemons publish on Zenoh (``psn/<device>/...``; docs/observers.md) on
this machine (``tcp/127.0.0.1:7447`` by default) or another (``--connect tcp/HOST:PORT``,
repeatable: several daemons, one viewer, a tab each) and shows the same views as ``psn-daemon
run --rrd/--rerun-serve``: recorded to an .rrd file, served for ``rerun --connect``, in a native
viewer, or in the web viewer. Stops on SIGINT/SIGTERM (or after ``--duration``) and finishes
the .rrd file (docs/live-view.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)

HELP = "show running daemons in rerun (subscribes on Zenoh; record, serve, or open a viewer)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from psn_daemon.config.rerun import add_rerun_arguments
    from psn_daemon.config.zenoh import DEFAULT_LISTEN

    p.add_argument("--connect", action="append", metavar="ENDPOINT", default=None,
                   help=f"a daemon's Zenoh endpoint, tcp/HOST:PORT (repeatable; default "
                        f"{DEFAULT_LISTEN[0]}, the daemon's default on this machine, unless "
                        f"--listen is given)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                   help="accept daemons' Zenoh sessions on ENDPOINT (repeatable; the daemons "
                        "connect with --zenoh-connect)")
    p.add_argument("--device", action="append", metavar="NAME", default=None,
                   help="show only this device (repeatable; default: every device)")
    p.add_argument("--config", "-c", type=Path, default=None,
                   help="a psn config whose rerun: section (drawing, outputs) and zenoh: "
                        "section (mode, TLS, access control) apply here")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds")
    p.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="how long to wait at start for the daemons' layouts (default 10)")
    # The daemon's `run` starts this command as its child and waits for this line on FD.
    p.add_argument("--ready-fd", type=int, default=None, help=argparse.SUPPRESS)
    add_rerun_arguments(p)


def run(args: argparse.Namespace) -> int:
    from psn_daemon.config.rerun import RerunConfig, settings_from
    from psn_daemon.config.zenoh import DEFAULT_LISTEN, ZenohConfig, check_endpoint
    from psn_daemon.errors import ConfigError
    from psn_daemon.view.live import LiveView
    from psn_daemon.viz import viewer

    base, zc = RerunConfig(), ZenohConfig()
    if args.config is not None:
        from psn_daemon.config import load_config

        cfg = load_config(args.config)
        base = cfg.sections.get("rerun") or base
        zc = cfg.sections.get("zenoh") or zc
    try:
        settings = settings_from(base, args)
        # By default the daemon's default endpoint on this machine; a view that listens waits
        # for daemons to connect to it and connects only where told.
        connect = tuple(check_endpoint(e) for e in
                        (args.connect or (() if args.listen else DEFAULT_LISTEN)))
        listen = tuple(check_endpoint(e) for e in (args.listen or ()))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not settings.active:
        if not viewer.has_display():
            raise ConfigError("nothing to show it in: give --rrd PATH, --rerun-serve [PORT] or "
                              "--web-viewer PORT (no display here for --spawn-viewer)")
        settings = settings_from(settings, argparse.Namespace(spawn_viewer=True))
    # The view connects to the daemons (and listens only where asked); it publishes nothing.
    zc = ZenohConfig(enabled=True, device=zc.device, mode=zc.mode, listen=listen, connect=connect,
                     multicast_scouting=zc.multicast_scouting, tls=zc.tls,
                     access_control=zc.access_control)
    stop = threading.Event()
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError):
            old[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        view = LiveView(settings, zc, devices=args.device or (),
                        announce=lambda line: print(line, file=sys.stderr, flush=True))
    except OSError as exc:
        print(f"psn-daemon view: {exc}", file=sys.stderr)
        return 2
    try:
        want = len(connect)                     # peers to wait for (none when only listening)
        end = time.monotonic() + args.wait     # both waits together
        if not view.wait_connected(want, timeout_s=args.wait):
            log.warning("view: connected to %d of %d endpoints so far (%s); waiting for the rest "
                        "in the background", view.peers(), want, ", ".join(connect))
        known = view.wait_devices(args.device or max(want, 1),
                                  timeout_s=max(0.1, end - time.monotonic())) \
            if not stop.is_set() else []
        print(f"view: showing {', '.join(sorted(known)) or 'no device yet'}", file=sys.stderr,
              flush=True)
        if args.ready_fd is not None:
            with contextlib.suppress(OSError):
                os.write(args.ready_fd, b"ready\n")
                os.close(args.ready_fd)
            # The daemon's child: stop when the daemon closes our stdin (or dies).
            threading.Thread(target=_stop_at_eof, args=(stop,), daemon=True).start()
        stop.wait(args.duration)
    finally:
        stats = view.close()
        for sig, h in old.items():
            signal.signal(sig, h)
    for name, s in sorted(stats.items()):
        print(f"view: {name}: {s.estimates} estimates ({s.lost} lost), {s.details} details, "
              f"{s.events} events, {s.truth} truth samples", file=sys.stderr)
    return 0


def _stop_at_eof(stop: threading.Event) -> None:
    """Read stdin to its end, then set ``stop``."""
    with contextlib.suppress(OSError, ValueError):
        while sys.stdin.buffer.read(4096):
            pass
    stop.set()
