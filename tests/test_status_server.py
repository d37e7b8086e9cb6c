"""The status socket is private and robust: its default path, its file mode, what it refuses to
replace, and its answers to malformed, oversized, incomplete and unread requests."""

from __future__ import annotations

import contextlib
import grp
import json
import os
import random
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from test_daemon_fakes import ROOT

from psn_daemon.cli.main import main
from psn_daemon.daemon import status_server as ss
from psn_daemon.daemon.status_server import (
    StatusServer,
    StatusSocketError,
    candidate_socket_paths,
    default_socket_path,
    query,
)

PSN4 = str(ROOT / "config" / "psn4.yaml")
DOC = {"version": 1, "health": "OK", "counters": {"frames": 7}}


@pytest.fixture
def server(tmp_path: Path) -> Any:
    srv = StatusServer(str(tmp_path / "s.sock"), lambda: DOC)
    yield srv
    srv.close()


def exchange(path: str, data: bytes, *, shut: bool, timeout_s: float = 5.0) -> bytes:
    """Send ``data`` (then close our writing side if ``shut``), read until the server closes."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        try:
            s.sendall(data)
            if shut:
                s.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered an oversized request and closed before we finished
        out = b""
        while True:
            try:
                b = s.recv(65536)
            except ConnectionResetError:
                break
            if not b:
                break
            out += b
    return out


# -- path and mode --------------------------------------------------------------------------------

def test_default_path_is_a_runtime_directory_never_tmp() -> None:
    assert default_socket_path({"RUNTIME_DIRECTORY": "/run/psn-daemon:/run/x"}) == \
        "/run/psn-daemon/status.sock"
    assert default_socket_path({"XDG_RUNTIME_DIR": "/run/user/1000"}) == \
        "/run/user/1000/psn-daemon.sock"
    assert default_socket_path({}) == "/run/psn-daemon/status.sock"
    assert default_socket_path({"PSN_STATUS_SOCKET": "/x/y.sock", "RUNTIME_DIRECTORY": "/r"}) \
        == "/x/y.sock"
    # a user's session still finds the system daemon
    assert candidate_socket_paths({"XDG_RUNTIME_DIR": "/run/user/1000"}) == \
        ["/run/user/1000/psn-daemon.sock", "/run/psn-daemon/status.sock"]


def test_socket_is_owner_only_and_group_readable_with_a_group(tmp_path: Path) -> None:
    p = str(tmp_path / "a.sock")
    srv = StatusServer(p, lambda: DOC)
    try:
        assert stat.S_IMODE(os.lstat(p).st_mode) == 0o600
        assert stat.S_ISSOCK(os.lstat(p).st_mode)
        assert query(p) == DOC
    finally:
        srv.close()
    assert not os.path.exists(p)
    assert [x.name for x in tmp_path.iterdir()] == []  # no temporary directory left behind
    group = grp.getgrgid(os.getegid()).gr_name
    p2 = str(tmp_path / "sub" / "b.sock")  # a missing directory is created, private
    srv = StatusServer(p2, lambda: DOC, group=group)
    try:
        st = os.lstat(p2)
        assert stat.S_IMODE(st.st_mode) == 0o660 and st.st_gid == os.getegid()
        assert stat.S_IMODE(os.stat(tmp_path / "sub").st_mode) == 0o750
    finally:
        srv.close()
    with pytest.raises(StatusSocketError, match="group 'no-such-group-psn' does not exist"):
        StatusServer(str(tmp_path / "c.sock"), lambda: DOC, group="no-such-group-psn")


def test_refuses_a_symlink_a_file_and_a_live_socket(tmp_path: Path, server: StatusServer) -> None:
    dead = tmp_path / "dead.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(dead))
    s.close()  # a stale socket of ours: a symlink to it is still refused
    link = tmp_path / "link.sock"
    link.symlink_to(dead)
    with pytest.raises(StatusSocketError, match="symbolic link"):
        StatusServer(str(link), lambda: DOC)
    assert link.is_symlink() and dead.exists()
    regular = tmp_path / "notes.txt"
    regular.write_text("keep me")
    with pytest.raises(StatusSocketError, match="not a socket"):
        StatusServer(str(regular), lambda: DOC)
    assert regular.read_text() == "keep me"
    with pytest.raises(StatusSocketError, match=rf"in use by another daemon \(pid {os.getpid()}\)"):
        StatusServer(server.path, lambda: DOC)
    assert query(server.path) == DOC
    StatusServer(str(dead), lambda: DOC).close()  # the stale socket itself is replaced


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to make a socket owned by another user")
def test_refuses_another_users_socket(tmp_path: Path) -> None:
    p = tmp_path / "theirs.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(p))
    s.close()
    os.chown(p, 65534, 65534)
    with pytest.raises(StatusSocketError, match="uid 65534"):
        StatusServer(str(p), lambda: DOC)
    assert os.lstat(p).st_uid == 65534


def test_run_exits_2_naming_the_refused_path(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    link = tmp_path / "s.sock"
    link.symlink_to(tmp_path / "elsewhere")
    rc = main(["run", "--config", PSN4, "--port", "loop://", "--status-socket", str(link),
               "--status-line", "off", "--sinks", "", "--duration", "2"])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"status socket {link} is a symbolic link" in err


# -- the protocol ---------------------------------------------------------------------------------

def expected_ok(data: bytes, shut: bool) -> bool | None:
    """The spec of a request, written out: the first line (up to the newline, or everything
    when the client closed its side) is ``status`` or empty, printable ASCII, and fits in 256
    bytes with its newline. None: the server must wait for more (the test never sends that)."""
    nl = data.find(b"\n")
    if nl < 0:
        if len(data) >= 256:
            return False
        if not shut:
            return None
        line = data
    else:
        if nl >= 256:
            return False
        line = data[:nl]
    line = line.removesuffix(b"\r")
    if not all(32 <= b <= 126 for b in line):
        return False
    return line.decode().strip() in ("", "status")


def random_request(rng: random.Random) -> tuple[bytes, bool]:
    kind = rng.randrange(6)
    if kind == 0:  # valid, in its spellings
        data = rng.choice([b"status\n", b"status\r\n", b"\n", b"  status \n", b"status"])
    elif kind == 1:  # random bytes of any length, up to twice the limit
        data = rng.randbytes(rng.randrange(0, 520))
    elif kind == 2:  # printable junk lines
        data = bytes(rng.randrange(32, 127) for _ in range(rng.randrange(0, 300))) + b"\n"
    elif kind == 3:  # a valid command with garbage after its line (ignored) or before it
        data = (b"status\n" + rng.randbytes(rng.randrange(1, 50))) if rng.random() < 0.5 \
            else rng.randbytes(rng.randrange(1, 10)) + b"status\n"
    elif kind == 4:  # oversized, no newline
        data = b"s" * rng.randrange(256, 4096)
    else:  # near the limit, with a newline
        data = b" " * rng.randrange(250, 260) + b"status\n"
    shut = True if b"\n" not in data else rng.random() < 0.5
    return data, shut


def test_1000_random_requests_each_get_the_document_or_an_error(server: StatusServer) -> None:
    rng = random.Random(16)
    n_ok = n_err = 0
    for _ in range(1000):
        data, shut = random_request(rng)
        want = expected_ok(data, shut)
        assert want is not None
        out = exchange(server.path, data, shut=shut)
        assert out.endswith(b"\n") and out.count(b"\n") == 1, (data, out)
        doc = json.loads(out)
        if want:
            assert doc == DOC, data
            n_ok += 1
        else:
            assert set(doc) == {"version", "error"} and doc["error"], (data, doc)
            n_err += 1
    assert n_ok > 150 and n_err > 400
    assert server.counters.served == n_ok and server.counters.errors == n_err
    assert query(server.path) == DOC  # still serving


def test_silent_client_gets_the_document_and_an_incomplete_request_an_error(
        server: StatusServer) -> None:
    t0 = time.monotonic()
    assert json.loads(exchange(server.path, b"", shut=False)) == DOC  # the read-only client
    assert time.monotonic() - t0 < ss.CLIENT_TIMEOUT_S
    t0 = time.monotonic()
    doc = json.loads(exchange(server.path, b"stat", shut=False))
    assert "incomplete request" in doc["error"]
    assert ss.CLIENT_TIMEOUT_S - 0.1 < time.monotonic() - t0 < ss.CLIENT_TIMEOUT_S + 1.0
    with pytest.raises(ValueError, match="unknown request 'shutdown'"):
        query(server.path, request=b"shutdown\n")


def test_100_clients_that_never_read_cannot_hold_the_server(tmp_path: Path) -> None:
    """A document far larger than a socket buffer, and 100 clients that ask and never read:
    each is dropped at the timeout, the server answers others meanwhile, and nothing leaks."""
    big = {"health": "OK", "blob": "x" * 600_000}
    srv = StatusServer(str(tmp_path / "s.sock"), lambda: big)
    stuck: list[socket.socket] = []
    fds0 = len(os.listdir("/proc/self/fd"))
    try:
        t0 = time.monotonic()
        for _ in range(100):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.connect(srv.path)
            # beyond MAX_CLIENTS a client may be answered busy and closed before it asks
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                s.sendall(b"status\n")
            stuck.append(s)
        time.sleep(0.3)
        # the server is not blocked on any of them: a newcomer is answered at once (busy,
        # since every slot is held by a stuck client)
        t1 = time.monotonic()
        out = exchange(srv.path, b"status\n", shut=True)
        assert time.monotonic() - t1 < 0.5
        assert "busy" in json.loads(out)["error"]
        deadline = t0 + ss.CLIENT_TIMEOUT_S + 2.0
        while srv.counters.timeouts + srv.counters.busy < 101 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.counters.timeouts == ss.MAX_CLIENTS
        assert srv.counters.busy == 100 - ss.MAX_CLIENTS + 1
        assert query(srv.path, timeout_s=5.0)["blob"] == big["blob"]
    finally:
        for s in stuck:
            s.close()
        srv.close()
    time.sleep(0.1)
    assert len(os.listdir("/proc/self/fd")) <= fds0


def test_a_flood_of_silent_clients_is_served_and_closed(server: StatusServer) -> None:
    """100 clients connect at once and never read or write: all are answered after the grace
    period and closed by the server (their documents sit unread in their buffers)."""
    socks = []
    for _ in range(100):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(server.path)
        socks.append(s)
    try:
        deadline = time.monotonic() + 5.0
        while server.counters.served + server.counters.busy < 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.counters.served + server.counters.busy == 100
        assert server.counters.served >= ss.MAX_CLIENTS
        for s in socks:  # each one got a whole answer and then the end of the stream
            s.settimeout(2.0)
            buf = b""
            while b := s.recv(65536):
                buf += b
            assert json.loads(buf) == DOC or "busy" in json.loads(buf)["error"]
    finally:
        for s in socks:
            s.close()
    assert query(server.path) == DOC


def test_a_broken_snapshot_is_an_error_answer_not_a_dead_server(tmp_path: Path) -> None:
    calls = []

    def snap() -> dict[str, Any]:
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")
        return DOC

    srv = StatusServer(str(tmp_path / "s.sock"), snap)
    try:
        with pytest.raises(ValueError, match="could not build its status"):
            query(srv.path)
        time.sleep(ss.SNAPSHOT_MAX_AGE_S * 2)
        assert query(srv.path) == DOC
    finally:
        srv.close()


def test_close_leaves_a_replacement_socket_alone(tmp_path: Path) -> None:
    p = str(tmp_path / "s.sock")
    srv = StatusServer(p, lambda: DOC)
    os.unlink(p)  # someone removed ours and put their own there
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    other.bind(p)
    try:
        srv.close()
        assert os.path.exists(p)
    finally:
        other.close()


def test_concurrent_clients_all_answered(server: StatusServer) -> None:
    got: list[dict[str, Any]] = []

    def one() -> None:
        got.append(query(server.path))

    ts = [threading.Thread(target=one) for _ in range(20)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(5.0)
    assert got == [DOC] * 20
