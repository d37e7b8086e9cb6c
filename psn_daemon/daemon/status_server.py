"""The status socket: a Unix stream socket that answers every connection with one JSON document
(the daemon's status snapshot) and closes it. Read by ``psn-daemon status``.

Runs in its own daemon thread so a slow client never touches the real-time loop; the snapshot
function reads plain counters the loop updates (ints and floats: torn reads are impossible in
CPython, and a snapshot a frame old is fine).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: protocol of the status document (a key of the document itself)
STATUS_VERSION = 1


def default_socket_path() -> str:
    """``$PSN_STATUS_SOCKET``, else ``$RUNTIME_DIRECTORY/status.sock`` (systemd's
    ``RuntimeDirectory=``), else ``$XDG_RUNTIME_DIR/psn-daemon.sock``, else
    ``/tmp/psn-daemon-<uid>.sock``."""
    if p := os.environ.get("PSN_STATUS_SOCKET"):
        return p
    if p := os.environ.get("RUNTIME_DIRECTORY"):
        return str(Path(p.split(":")[0]) / "status.sock")
    if p := os.environ.get("XDG_RUNTIME_DIR"):
        return str(Path(p) / "psn-daemon.sock")
    return f"/tmp/psn-daemon-{os.getuid()}.sock"


class StatusServer:
    """Serves ``snapshot()`` as JSON on the Unix socket ``path``.

    :param path: socket path; a stale socket file left by a dead daemon is replaced, a live
        one (another daemon answering) is an error.
    :raises OSError: if the socket cannot be bound (or another daemon owns it).
    """

    def __init__(self, path: str, snapshot: Callable[[], dict[str, Any]]) -> None:
        self.path = path
        self._snapshot = snapshot
        self._stop = threading.Event()
        if os.path.exists(path):
            if _alive(path):
                raise OSError(f"status socket {path} is in use by another daemon")
            os.unlink(path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(path)
        self._sock.listen(4)
        self._sock.settimeout(0.2)
        self._thread = threading.Thread(target=self._serve, name="psn-status", daemon=True)
        self._thread.start()
        log.info("status socket at %s", path)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            with conn:
                try:
                    doc = self._snapshot()
                    conn.settimeout(1.0)
                    conn.sendall(json.dumps(doc, default=_jsonable, allow_nan=True).encode() + b"\n")
                except Exception:  # a broken snapshot must not kill the server thread
                    log.exception("status snapshot failed")

    def close(self) -> None:
        """Stop serving and remove the socket file; idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sock.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)


def _alive(path: str) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(path)
        return True
    except OSError:
        return False
    finally:
        s.close()


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "name"):
        return o.name
    return str(o)


def query(path: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """Connect to a daemon's status socket and return its document.

    :raises OSError: if no daemon answers at ``path``.
    :raises ValueError: if the answer is not a JSON object.
    """
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        chunks = []
        while True:
            b = s.recv(65536)
            if not b:
                break
            chunks.append(b)
    doc = json.loads(b"".join(chunks))
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc
