"""The status socket: a private Unix stream socket that answers one request per connection with
one JSON document (the daemon's status snapshot) and closes it. Read by ``psn-daemon status``.

Protocol (one exchange per connection):

- The client sends one request line of at most :data:`MAX_REQUEST_BYTES` bytes, ``status\\n``
  (an empty line, or ``status`` followed by the end of its writing side, is the same request).
  A client that sends nothing for :data:`REQUEST_GRACE_S` is also answered with the document,
  so ``socat - UNIX-CONNECT:PATH`` and read-only clients work.
- The answer is the document as one JSON line, then the server closes the connection.
- A malformed request (an unknown command, a control or non-ASCII byte) or an oversized one (no
  newline within :data:`MAX_REQUEST_BYTES`), or one left incomplete for
  :data:`CLIENT_TIMEOUT_S`, is answered ``{"version": 1, "error": "..."}`` and closed.
- Each connection lives at most :data:`CLIENT_TIMEOUT_S`: a client that does not read its
  answer is dropped then. At most :data:`MAX_CLIENTS` connections are served at once; more are
  answered ``{"error": "busy ..."}`` and closed. Per-client memory is bounded by
  :data:`MAX_REQUEST_BYTES` in and one document out.

The server is one thread multiplexing non-blocking sockets (``selectors``), so no client, slow or
hostile, can hold another one up or touch the real-time loop; the snapshot function reads plain
counters the loop updates (ints and floats: torn reads are impossible in CPython, and a snapshot
a frame old is fine). A snapshot is rendered at most once per :data:`SNAPSHOT_MAX_AGE_S`
however many clients ask, which bounds the server's share of the interpreter under a flood.

The socket file is private: mode 0600, or 0660 with a group; the server refuses to replace a
symbolic link, anything that is not a socket, a socket of another user, or a live daemon's socket
(:class:`StatusSocketError`), and replaces a stale socket of its own user.
"""

from __future__ import annotations

import contextlib
import grp
import json
import logging
import os
import pwd
import selectors
import socket
import stat
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from psn_daemon.daemon.socket_paths import (  # noqa: F401 - also this module's API
    SOCKET_NAME,
    SYSTEM_RUNTIME_DIR,
    candidate_socket_paths,
    default_socket_path,
)
from psn_daemon.errors import PsnError

log = logging.getLogger(__name__)

#: protocol of the status document (a key of the document itself)
STATUS_VERSION = 1
#: longest request line, newline included, bytes
MAX_REQUEST_BYTES = 256
#: a client silent this long after connecting is answered with the document, s
REQUEST_GRACE_S = 0.2
#: longest life of one connection (request and answer), s
CLIENT_TIMEOUT_S = 2.0
#: connections served at once; more are told "busy"
MAX_CLIENTS = 32
#: a rendered snapshot is reused for this long, s
SNAPSHOT_MAX_AGE_S = 0.05
#: the commands a request line may hold (the empty line is ``status``)
COMMANDS = ("status",)


class StatusSocketError(PsnError, OSError):
    """The status socket cannot be created at its path (the message says why and what to do)."""


# -- creating the socket file ---------------------------------------------------------------------


def _owner(uid: int) -> str:
    try:
        return f"user {pwd.getpwuid(uid).pw_name!r} (uid {uid})"
    except KeyError:
        return f"uid {uid}"


def _peer_pid(path: str) -> int | None:
    """The pid of the process listening at ``path`` (None: nobody answers)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(path)
        cred = s.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        return int(struct.unpack("3i", cred)[0])
    except OSError:
        return None
    finally:
        s.close()


def _clear_path(path: str) -> None:
    """Remove a stale socket of ours at ``path``; refuse everything else there.

    :raises StatusSocketError: ``path`` is a symlink, not a socket, another user's, or live.
    """
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    hint = "remove it, or give another path with --status-socket"
    if stat.S_ISLNK(st.st_mode):
        raise StatusSocketError(f"status socket {path} is a symbolic link; refusing to replace "
                                f"it ({hint})")
    if st.st_uid != os.geteuid():
        raise StatusSocketError(f"status socket {path} belongs to {_owner(st.st_uid)}, not to "
                                f"this daemon's {_owner(os.geteuid())}; refusing to replace it "
                                f"({hint})")
    if not stat.S_ISSOCK(st.st_mode):
        raise StatusSocketError(f"{path} exists and is not a socket; refusing to replace it "
                                f"({hint})")
    pid = _peer_pid(path)
    if pid is not None:
        raise StatusSocketError(f"status socket {path} is in use by another daemon (pid {pid})")
    os.unlink(path)
    log.info("replaced the stale status socket %s", path)


def _gid(group: str | int) -> int:
    if isinstance(group, int):
        return group
    try:
        return grp.getgrnam(group).gr_gid
    except KeyError:
        if group.isdigit():
            return int(group)
        raise StatusSocketError(f"status socket group {group!r} does not exist") from None


def bind_private(path: str, group: str | int | None = None) -> socket.socket:
    """A listening Unix socket at ``path``, mode 0600 (0660 and group ``group`` if given).

    The socket is bound in a fresh 0700 directory beside ``path``, given its mode and group
    there, and hard-linked into place, so it is never reachable with a wider mode and never
    replaces a file that appeared meanwhile. A missing parent directory is created 0700 (0750
    with a group).

    :raises StatusSocketError: see :func:`_clear_path`; or the directory or group is not ours.
    """
    parent = os.path.dirname(os.path.abspath(path))
    gid = _gid(group) if group is not None else None
    if not os.path.isdir(parent):
        try:
            os.makedirs(parent, mode=0o750 if gid is not None else 0o700)
            if gid is not None and os.stat(parent).st_gid != gid:
                os.chown(parent, -1, gid)
        except OSError as exc:
            raise StatusSocketError(
                f"cannot create the status socket's directory {parent} ({exc.strerror}): run "
                "under systemd (RuntimeDirectory=), set XDG_RUNTIME_DIR, or give "
                "--status-socket PATH (or none)") from exc
    _clear_path(path)
    try:
        tmpdir = tempfile.mkdtemp(prefix=".psn-status-", dir=parent)
    except OSError as exc:
        raise StatusSocketError(f"cannot create the status socket in {parent} "
                                f"({exc.strerror})") from exc
    tmp = os.path.join(tmpdir, SOCKET_NAME)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.bind(tmp)
        # no chown(2) when the file has the group already (the daemon's own group): a unit whose
        # SystemCallFilter= denies @chown still gets a group-readable socket that way
        if gid is not None and os.stat(tmp).st_gid != gid:
            try:
                os.chown(tmp, -1, gid)
            except PermissionError as exc:
                raise StatusSocketError(f"cannot give the status socket to group {group!r}: "
                                        "this daemon is not a member of it") from exc
        os.chmod(tmp, 0o660 if gid is not None else 0o600)
        try:
            os.link(tmp, path)
        except FileExistsError as exc:
            raise StatusSocketError(f"{path} appeared while the status socket was being "
                                    "created; refusing to replace it") from exc
        sock.listen(16)
        return sock
    except BaseException:
        sock.close()
        raise
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        with contextlib.suppress(OSError):
            os.rmdir(tmpdir)


# -- the server -----------------------------------------------------------------------------------


@dataclass
class ServerCounters:
    """What the server did since it started (for tests and diagnostics)."""

    served: int = 0       #: documents sent in full
    errors: int = 0       #: malformed, oversized or incomplete requests answered with an error
    busy: int = 0         #: connections refused beyond MAX_CLIENTS
    timeouts: int = 0     #: connections dropped at CLIENT_TIMEOUT_S with their answer unread


@dataclass
class _Client:
    conn: socket.socket
    t0: float
    inbuf: bytearray = field(default_factory=bytearray)
    out: memoryview | None = None
    is_error: bool = False


def _error_doc(text: str) -> bytes:
    return json.dumps({"version": STATUS_VERSION, "error": text}).encode() + b"\n"


def parse_request(data: bytes, eof: bool) -> tuple[str, str | None] | None:
    """Decide a request from the bytes received so far.

    :param data: the bytes received (at most ``MAX_REQUEST_BYTES + 1`` of them).
    :param eof: the client closed its writing side.
    :returns: None while more bytes may complete the request; else ``(command, None)`` or
        ``("", error text)``.
    """
    nl = data.find(b"\n")
    if nl < 0:
        if len(data) >= MAX_REQUEST_BYTES:
            return "", f"request longer than {MAX_REQUEST_BYTES} bytes"
        if not eof:
            return None
        line = bytes(data)
    else:
        if nl + 1 > MAX_REQUEST_BYTES:
            return "", f"request longer than {MAX_REQUEST_BYTES} bytes"
        line = bytes(data[:nl])
    if line.endswith(b"\r"):
        line = line[:-1]
    if any(b < 0x20 or b > 0x7E for b in line):
        return "", "malformed request: expected one line of printable ASCII, e.g. 'status'"
    cmd = line.decode("ascii").strip()
    if cmd == "":
        cmd = "status"
    if cmd not in COMMANDS:
        shown = cmd if len(cmd) <= 40 else cmd[:40] + "..."
        return "", f"unknown request {shown!r}; expected one of: {', '.join(COMMANDS)}"
    return cmd, None


class StatusServer:
    """Serves ``snapshot()`` as JSON on the private Unix socket ``path`` (protocol: module
    docstring).

    :param path: socket path; see :func:`bind_private` for what may already be there.
    :param snapshot: returns the status document (JSON-able; numpy arrays and enums allowed).
    :param group: group that may read the status (mode 0660), or None for the owner only (0600).
    :raises StatusSocketError: the socket cannot be created at ``path``.
    """

    def __init__(self, path: str, snapshot: Callable[[], dict[str, Any]], *,
                 group: str | int | None = None) -> None:
        self.path = path
        self._snapshot = snapshot
        self.counters = ServerCounters()
        self._stop = threading.Event()
        self._sock = bind_private(path, group)
        st = os.stat(path)
        self._ident = (st.st_dev, st.st_ino)
        self._sock.setblocking(False)
        self._wake_r, self._wake_w = os.pipe()
        self._doc: bytes = b""
        self._doc_t = -1e9
        self._thread = threading.Thread(target=self._serve, name="psn-status", daemon=True)
        self._thread.start()
        log.info("status socket at %s (mode %s)", path, "0660" if group is not None else "0600")

    # -- the loop -----------------------------------------------------------------------------

    def _serve(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, None)
        sel.register(self._wake_r, selectors.EVENT_READ, None)
        clients: dict[int, _Client] = {}
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                wait = 0.5
                for c in clients.values():
                    due = c.t0 + (CLIENT_TIMEOUT_S if c.inbuf or c.out is not None
                                  else REQUEST_GRACE_S)
                    wait = min(wait, max(0.0, due - now))
                for key, events in sel.select(wait):
                    if key.fileobj is self._sock:
                        self._accept(sel, clients)
                    elif key.fileobj == self._wake_r:
                        continue
                    else:
                        c = clients.get(key.fd)
                        if c is not None:
                            self._service(sel, clients, c, events)
                self._expire(sel, clients, time.monotonic())
        except Exception:  # a bug here must not take the daemon down; status just stops
            log.exception("status server failed; the status socket no longer answers")
        finally:
            for c in list(clients.values()):
                self._drop(sel, clients, c)
            sel.close()

    def _accept(self, sel: selectors.BaseSelector, clients: dict[int, _Client]) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE and the like: keep serving the clients we have
                log.warning("status socket: accept failed (%s)", exc)
                return
            conn.setblocking(False)
            if len(clients) >= MAX_CLIENTS:
                self.counters.busy += 1
                with contextlib.suppress(OSError):
                    conn.send(_error_doc(f"busy: {MAX_CLIENTS} clients already connected"))
                conn.close()
                continue
            c = _Client(conn, time.monotonic())
            clients[conn.fileno()] = c
            sel.register(conn, selectors.EVENT_READ, None)

    def _service(self, sel: selectors.BaseSelector, clients: dict[int, _Client], c: _Client,
                 events: int) -> None:
        if c.out is None and events & selectors.EVENT_READ:
            try:
                data = c.conn.recv(MAX_REQUEST_BYTES + 1 - len(c.inbuf))
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(sel, clients, c)
                return
            c.inbuf += data
            decided = parse_request(bytes(c.inbuf), eof=not data)
            if decided is None:
                return
            _cmd, err = decided  # one command so far: every valid request is "status"
            self._answer(sel, clients, c, err)
        elif c.out is not None and events & selectors.EVENT_WRITE:
            self._send(sel, clients, c)

    def _answer(self, sel: selectors.BaseSelector, clients: dict[int, _Client], c: _Client,
                err: str | None) -> None:
        if err is not None:
            c.is_error = True
            payload = _error_doc(err)
        else:
            payload = self._render()
        c.out = memoryview(payload)
        sel.modify(c.conn, selectors.EVENT_WRITE, None)
        self._send(sel, clients, c)

    def _send(self, sel: selectors.BaseSelector, clients: dict[int, _Client], c: _Client) -> None:
        assert c.out is not None
        try:
            n = c.conn.send(c.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # the client went away
            self._drop(sel, clients, c)
            return
        c.out = c.out[n:]
        if not c.out:
            if c.is_error:
                self.counters.errors += 1
            else:
                self.counters.served += 1
            self._drop(sel, clients, c)

    def _expire(self, sel: selectors.BaseSelector, clients: dict[int, _Client], now: float) -> None:
        for c in list(clients.values()):
            if c.out is None and not c.inbuf and now >= c.t0 + REQUEST_GRACE_S:
                self._answer(sel, clients, c, None)  # a silent client asks for the status
            elif now >= c.t0 + CLIENT_TIMEOUT_S:
                if c.out is None:  # a partial request: answered once, then dropped if unread
                    self._answer(sel, clients, c, "incomplete request: no newline within "
                                 f"{CLIENT_TIMEOUT_S:g} s")
                if c.conn.fileno() in clients:
                    self.counters.timeouts += 1
                    self._drop(sel, clients, c)

    def _drop(self, sel: selectors.BaseSelector, clients: dict[int, _Client], c: _Client) -> None:
        fd = c.conn.fileno()
        if fd >= 0 and clients.pop(fd, None) is not None:
            with contextlib.suppress(KeyError, ValueError):
                sel.unregister(c.conn)
        c.conn.close()

    def _render(self) -> bytes:
        now = time.monotonic()
        if now - self._doc_t > SNAPSHOT_MAX_AGE_S:
            try:
                doc = self._snapshot()
                self._doc = json.dumps(doc, default=_jsonable, allow_nan=True).encode() + b"\n"
            except Exception:  # a broken snapshot must not kill the server thread
                log.exception("status snapshot failed")
                return _error_doc("the daemon could not build its status (see its log)")
            self._doc_t = now
        return self._doc

    # -- lifecycle ----------------------------------------------------------------------------

    def close(self) -> None:
        """Stop serving and remove the socket file (if it is still ours); idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        self._sock.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(OSError):
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._ident:
                os.unlink(self.path)


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "name"):
        return o.name
    return str(o)


def query(path: str, timeout_s: float = 2.0, request: bytes = b"status\n") -> dict[str, Any]:
    """Connect to a daemon's status socket, send ``request`` and return its document.

    :raises OSError: if no daemon answers at ``path``.
    :raises ValueError: if the answer is not a JSON object, or is the server's error answer.
    """
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall(request)
        chunks = []
        while True:
            b = s.recv(65536)
            if not b:
                break
            chunks.append(b)
    doc = json.loads(b"".join(chunks))
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    if "error" in doc and "health" not in doc:
        raise ValueError(f"{path}: the daemon answered: {doc['error']}")
    return doc
