"""Link: one suite over loop:// and a pty, plus open/close/unplug errors and the backoff."""

from __future__ import annotations

import contextlib
import os
import random
import tty
from collections.abc import Iterator

import pytest

from psn_daemon.errors import LinkIOError, LinkOpenError, PsnError
from psn_daemon.link import Link, open_link
from psn_daemon.link.backoff import Backoff


class PtyPeer:
    """The far end of a pty: what a board would write and read."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def read(self) -> bytes:
        return os.read(self.master, 4096)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@pytest.fixture(params=["loop", "pty"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[Link, object]]:
    """(link, peer): bytes the peer writes arrive at the link (for loop://, the link itself)."""
    if request.param == "loop":
        link = open_link("loop://")
        yield link, link
        link.close()
    else:
        peer = PtyPeer()
        link = open_link(peer.path)
        yield link, peer
        link.close()
        peer.close()


def test_read_returns_what_arrived_and_empty_on_timeout(pair: tuple[Link, object]) -> None:
    link, peer = pair
    assert link.read(0.01) == b""
    peer.write(b"abc\x00def")  # type: ignore[attr-defined]
    got = b""
    for _ in range(50):
        got += link.read(0.05)
        if len(got) >= 7:
            break
    assert got == b"abc\x00def"


def test_write_reaches_the_peer(pair: tuple[Link, object]) -> None:
    link, peer = pair
    link.write(b"\x01\x02\x00")
    if isinstance(peer, PtyPeer):
        assert peer.read() == b"\x01\x02\x00"
    else:
        assert link.read(0.1) == b"\x01\x02\x00"


def test_close_is_idempotent_and_later_calls_raise(pair: tuple[Link, object]) -> None:
    link, _ = pair
    with link:
        pass
    link.close()
    assert link.closed
    with pytest.raises(LinkIOError):
        link.read(0.01)
    with pytest.raises(LinkIOError):
        link.write(b"x")


def test_open_errors_are_typed(tmp_path: object) -> None:
    with pytest.raises(LinkOpenError) as ei:
        open_link("/dev/does-not-exist-psn")
    assert isinstance(ei.value, PsnError) and isinstance(ei.value, OSError)
    assert "does-not-exist" in str(ei.value) and ei.value.__cause__ is not None


def test_a_second_open_of_the_same_port_fails_exclusive() -> None:
    peer = PtyPeer()
    try:
        with open_link(peer.path), pytest.raises(LinkOpenError):
            open_link(peer.path)
    finally:
        peer.close()


def test_unplug_is_a_link_io_error_and_close_still_works() -> None:
    peer = PtyPeer()
    link = open_link(peer.path)
    peer.close()  # the board vanished (USB unplug)
    with pytest.raises(LinkIOError):
        for _ in range(20):
            link.read(0.05)
    link.close()
    link.close()


def test_backoff_doubles_to_the_cap_with_bounded_jitter_and_resets() -> None:
    b = Backoff(0.1, 1.0, jitter=0.25, rng=random.Random(3))
    delays = [b.next() for _ in range(7)]
    nominal = [0.1, 0.2, 0.4, 0.8, 1.0, 1.0, 1.0]
    for d, n in zip(delays, nominal, strict=True):
        assert 0.75 * n <= d <= n
    assert len(set(delays)) == len(delays)  # jittered
    b.reset()
    assert 0.075 <= b.next() <= 0.1 and b.attempts == 1
    nj = Backoff(0.1, 0.3, jitter=0.0)
    assert [nj.next() for _ in range(4)] == [0.1, 0.2, 0.3, 0.3]
    with pytest.raises(ValueError):
        Backoff(1.0, 0.5)
