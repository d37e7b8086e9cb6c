"""Viewer processes and addresses: the gRPC URL and viewer command printed at start-up, a local
native viewer (only where there is a display), and the web viewer served over HTTP.

Nothing here blocks for more than a few milliseconds: a viewer that cannot run is detected
before it is started (no display, no binary), and a started one is watched without waiting.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import urllib.parse
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class ViewerUnavailableError(RuntimeError):
    """A viewer cannot be started here; the message says why and what to do instead."""


def grpc_url(host: str, port: int) -> str:
    """The URL a viewer connects to: ``rerun+http://HOST:PORT/proxy`` (IPv6 in brackets)."""
    h = f"[{host}]" if ":" in host else host
    return f"rerun+http://{h}:{port}/proxy"


def public_host(bind: str) -> str:
    """The host name to print for a server bound to ``bind``: the bind address itself, or this
    machine's host name when bound to every interface (0.0.0.0 or ::)."""
    if ipaddress.ip_address(bind).is_unspecified:
        return socket.gethostname()
    return bind


def web_url(host: str, web_port: int, grpc: str) -> str:
    """The page a browser opens: the web viewer, told which gRPC server to read."""
    h = f"[{host}]" if ":" in host else host
    return f"http://{h}:{web_port}/?url={urllib.parse.quote(grpc, safe='')}"


def check_port_free(bind: str, port: int) -> None:
    """Raise :class:`OSError` naming the address when ``bind:port`` cannot be listened on.

    rerun's gRPC server reports a busy port only asynchronously (a log line, then silence), so
    the sink checks first. A small race remains (another process may take the port between the
    check and rerun's bind); the server's log line then still says so.
    """
    fam = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind, port))
            s.listen(1)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot listen on {bind}:{port}: {exc.strerror}") from None


def free_port(bind: str) -> int:
    """A TCP port that is free on ``bind`` right now (for ``port: 0``)."""
    fam = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])


def rerun_binary() -> str:
    """Path of the ``rerun`` viewer binary: the one inside the rerun-sdk wheel (``rerun_cli``)
    first, since the venv's ``bin/rerun`` is a Python wrapper that starts it as a child (a
    signal to the wrapper would leave the viewer running); then ``rerun`` on PATH."""
    with contextlib.suppress(ImportError):
        import rerun_cli

        cand = Path(rerun_cli.__file__).parent / "rerun"
        if cand.is_file() and os.access(cand, os.X_OK):
            return str(cand)
    cand = Path(sys.executable).parent / "rerun"
    if cand.is_file() and os.access(cand, os.X_OK):
        return str(cand)
    found = shutil.which("rerun")
    if found is None:
        raise ViewerUnavailableError("the rerun viewer binary was not found (pip install rerun-sdk==0.41.*)")
    return found


def has_display(env: dict[str, str] | None = None) -> bool:
    """True when a native window can open: DISPLAY, WAYLAND_DISPLAY or WAYLAND_SOCKET is set."""
    e = os.environ if env is None else env
    return any(e.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def spawn_native_viewer(url: str) -> subprocess.Popen[bytes]:
    """Start a native viewer attached to the server at ``url``; returns at once.

    Raises :class:`ViewerUnavailableError` without trying when there is no display or no binary
    (rerun's own ``spawn()`` would block ~11 s and then die silently there).
    """
    if not has_display():
        raise ViewerUnavailableError("no display (neither DISPLAY nor WAYLAND_DISPLAY is set)")
    exe = rerun_binary()
    return subprocess.Popen([exe, "--connect", url], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def serve_web_viewer(bind: str, web_port: int, url: str) -> subprocess.Popen[bytes]:
    """Serve rerun's web viewer on ``bind:web_port`` (HTTP), pointed at the gRPC server ``url``.

    A separate ``rerun --serve-web`` process, because the SDK's ``serve_web_viewer`` always
    listens on every interface; this one honours ``bind``. Returns at once.
    """
    check_port_free(bind, web_port)
    exe = rerun_binary()
    env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
    return subprocess.Popen([exe, "--serve-web", "--bind", bind, "--web-viewer-port", str(web_port), url],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env, start_new_session=True)


def stop_process(proc: subprocess.Popen[Any] | None, timeout_s: float = 3.0,
                 sig: int = signal.SIGINT) -> None:
    """Stop a process we started: ``sig`` (default SIGINT, as rerun ignores SIGTERM for a
    while; the daemon stops cleanly on SIGTERM), then kill after ``timeout_s``."""
    if proc is None or proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)
