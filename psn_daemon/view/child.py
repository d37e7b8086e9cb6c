"""``psn-daemon run --rrd/--rerun-serve/--web-viewer``: the daemon starts ``psn-daemon view`` as
its child process, connected to the daemon's own Zenoh endpoint, so one command still runs the
board, the estimator and the rerun view (``tools/run-demo``).

The child is started after the daemon's sinks (its Zenoh session listening) and before the
loop: the daemon waits until the child is subscribed and has the device's layout (a line on a
pipe, :data:`READY_TIMEOUT_S` at most), so the view has every estimate from the first. The child
runs in its own session (a Ctrl-C on the terminal stops the daemon, which then stops the view)
and stops when its stdin closes: when the daemon closes it after its own sinks are closed, or
when the daemon dies, whatever the cause. It then writes what has arrived and finishes the
.rrd file.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from psn_daemon.config.rerun import RerunConfig, settings_from

log = logging.getLogger(__name__)

#: how long the daemon waits for the view to be subscribed, s (Python, numpy, rerun, Zenoh)
READY_TIMEOUT_S = 30.0
#: how long the daemon waits for the view to finish its outputs at the end, s
STOP_TIMEOUT_S = 30.0


def connect_endpoint(listen: str) -> str:
    """The endpoint a local subscriber connects to for a ``listen`` endpoint: the same, with
    an unspecified address (``0.0.0.0``, ``[::]``) replaced by loopback."""
    proto, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]"):
        host = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
    return f"{proto}/{host}:{port}"


def view_arguments(s: RerunConfig, connect: str, device: str, config: Path | None) -> list[str]:
    """``psn-daemon view``'s command line for the daemon's rerun settings."""
    cmd = ["view", "--connect", connect, "--device", device]
    if config is not None:
        cmd += ["--config", str(config)]
    if s.rrd:
        cmd += ["--rrd", s.rrd]
    if s.serve or s.needs_server:
        cmd += ["--rerun-serve", str(s.port), "--rerun-bind", s.bind,
                "--rerun-memory-limit", s.server_memory_limit]
    if s.spawn_viewer:
        cmd.append("--spawn-viewer")
    if s.web_viewer_port is not None:
        cmd += ["--web-viewer", str(s.web_viewer_port)]
    return cmd


class ViewProcess:
    """A ``psn-daemon view`` child of the daemon (see the module docstring)."""

    def __init__(self, args: list[str]) -> None:
        self.args = args
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready = False

    def start(self, timeout_s: float = READY_TIMEOUT_S) -> bool:
        """Start the child and wait until it is subscribed; False (logged) if it is not ready
        within ``timeout_s`` or exited (the daemon runs on; the view may still come up)."""
        r, w = os.pipe()
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "psn_daemon.cli.main", *self.args, "--ready-fd", str(w)],
                pass_fds=(w,), stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env,
                start_new_session=True)
        finally:
            os.close(w)
        try:
            end = time.monotonic() + timeout_s
            line = b""
            while not line.endswith(b"\n"):
                left = end - time.monotonic()
                if left <= 0 or not select.select([r], [], [], left)[0]:
                    log.error("rerun: the view is not ready after %g s; the daemon starts without "
                              "waiting for it", timeout_s)
                    return False
                chunk = os.read(r, 64)
                if not chunk:
                    log.error("rerun: the view exited at start-up (code %s); the daemon runs "
                              "without it", self.proc.wait())
                    return False
                line += chunk
            self.ready = True
            return True
        finally:
            os.close(r)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """End the view's input: it writes what has arrived and finishes its outputs. Waits up
        to ``timeout_s``, then kills it; returns its exit code."""
        p = self.proc
        if p is None:
            return None
        with contextlib.suppress(OSError):
            if p.stdin is not None:
                p.stdin.close()
        try:
            code = p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.error("rerun: the view did not finish within %g s; killed", timeout_s)
            p.kill()
            return p.wait()
        if code != 0 and self.ready:
            log.error("rerun: the view exited with code %d (its output above says why)", code)
        return code


def with_zenoh_for_view(cfg: Any, args: Any) -> Any:
    """``cfg`` with the Zenoh session on when a rerun output is asked for (the view subscribes
    to it), whatever ``zenoh.enabled`` or ``--no-zenoh`` say (logged); else ``cfg`` itself."""
    import dataclasses

    from psn_daemon.config.zenoh import ZenohConfig

    try:
        active = settings_from(cfg.sections.get("rerun"), args).active
    except ValueError:
        return cfg                              # start_for_daemon says what is wrong
    zc = cfg.sections.get("zenoh") or ZenohConfig()
    if not active or (zc.enabled and not getattr(args, "no_zenoh", False)):
        return cfg
    log.info("rerun: the view subscribes to the daemon on Zenoh, so its session is on "
             "(zenoh.enabled / --no-zenoh are overridden by the rerun outputs)")
    if args is not None and getattr(args, "no_zenoh", False):
        args.no_zenoh = False
    return dataclasses.replace(cfg, sections={**cfg.sections,
                                              "zenoh": dataclasses.replace(zc, enabled=True)})


def start_for_daemon(cfg: Any, args: Any, config_path: Path | None,
                     sinks: Sequence[Any]) -> ViewProcess | None:
    """The daemon's view child for its rerun settings (config ``rerun:`` section and
    ``--rrd/--rerun-serve/...``), started and waited for; None when rerun is not asked for or
    cannot be (logged: the daemon runs on without it). ``sinks`` are the daemon's, built: the
    Zenoh sink among them has its session open."""
    from psn_daemon.config.zenoh import ZenohConfig, with_arguments

    try:
        s = settings_from(cfg.sections.get("rerun"), args)
    except ValueError as exc:
        log.error("rerun: %s; running without the view", exc)
        return None
    if not s.active:
        return None
    zc = with_arguments(cfg.sections.get("zenoh") or ZenohConfig(), args)
    if not any(getattr(x, "name", None) == "zenoh" for x in sinks):
        log.error("rerun: the view subscribes to the daemon on Zenoh, and this daemon has no "
                  "Zenoh session (see the line above); running without the view")
        return None
    if not zc.listen:
        log.error("rerun: the view subscribes to the daemon on Zenoh, and this daemon listens on "
                  "no endpoint (zenoh.listen is empty); running without the view")
        return None
    ep = connect_endpoint(zc.listen[0])
    if ep.endswith(":0"):
        log.error("rerun: the view cannot find the daemon's Zenoh port (zenoh.listen %s has port "
                  "0); running without the view", zc.listen[0])
        return None
    v = ViewProcess(view_arguments(s, ep, zc.device, config_path))
    v.start()
    return v
