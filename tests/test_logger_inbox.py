"""The rerun logger process's inbox: who takes the loop's rows from the ring, and when.

While the recording opens (rerun loads), the reader thread takes the ring every 10 ms, so the
loop's rows do not pile up in it. Once the main thread has taken once, only the main thread
takes the ring, at its batch period: the reader thread then wakes for the pipe alone (a thread
of the logger's waking every 10 ms slows the loop's steps it overlaps). Rows arrive whole and in
order either way, events from the pipe arrive at once, and at ``close`` the whole ring is taken.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import threading
import time
from collections.abc import Iterator

import pytest
from test_daemon_run import wait_for

from psn_daemon.viz.logger_proc import OBJ, RAW, _Inbox, event_record, record
from psn_daemon.viz.ring import ShmRing


class CountingRing:
    """The child's end of the ring, counting the takes of each thread."""

    def __init__(self, ring: ShmRing) -> None:
        self.ring = ring
        self.calls: dict[str, int] = {}

    def _count(self) -> None:
        name = threading.current_thread().name
        self.calls[name] = self.calls.get(name, 0) + 1

    def take(self) -> bytes:
        self._count()
        return self.ring.take()

    def take_all(self) -> bytes:
        self._count()
        return self.ring.take_all()


@pytest.fixture
def inbox() -> Iterator[tuple[_Inbox, ShmRing, int, CountingRing]]:
    r_fd, w_fd = os.pipe()
    writer = ShmRing.create(1 << 16)
    reader = CountingRing(ShmRing(os.dup(writer.fd), 1 << 16))
    box = _Inbox(r_fd, reader)
    yield box, writer, w_fd, reader
    with contextlib.suppress(OSError):
        os.close(w_fd)
    box.thread.join(timeout=2.0)
    writer.close()
    reader.ring.close()
    os.close(r_fd)


def _raw(k: int) -> bytes:
    return record(RAW, bytes([k]) * 12)


def _bodies(box: _Inbox) -> list[bytes]:
    with box.lock:
        return [body for kind, body in box._loop_records if kind == RAW]


def test_reader_takes_the_ring_only_until_the_main_thread_does(inbox) -> None:  # type: ignore[no-untyped-def]
    box, ring, _, counting = inbox
    # Before the main thread's first take (the recording is still opening): the reader thread
    # keeps the ring empty.
    for k in range(5):
        assert ring.put(_raw(k))
    assert wait_for(lambda: len(_bodies(box)) == 5), "rows piled up in the ring during start-up"
    assert counting.calls.get("rerun-inbox", 0) >= 2

    box.take()                                  # the main thread's first take
    time.sleep(0.05)                            # a reader wake-up already under way ends
    before = counting.calls.get("rerun-inbox", 0)
    for k in range(5, 10):
        assert ring.put(_raw(k))
    time.sleep(0.3)                             # 30 of the old 10 ms polls
    assert counting.calls.get("rerun-inbox", 0) == before, "the reader thread still polls"
    assert len(_bodies(box)) == 5               # nobody took the new rows yet ...

    box.take()                                  # ... the main thread does, a call late
    box.take()                                  # (the ring's rule, ShmRing.take)
    assert _bodies(box) == [bytes([k]) * 12 for k in range(10)]


def test_events_arrive_at_once_and_close_takes_the_whole_ring(inbox) -> None:  # type: ignore[no-untyped-def]
    box, ring, w_fd, _ = inbox
    box.take()
    os.write(w_fd, event_record(1234, "WARN", "board disconnected"))
    assert wait_for(lambda: bool(box._ev[0]))
    for k in range(3):
        assert ring.put(_raw(k))
    os.write(w_fd, record(OBJ, pickle.dumps(("close",))))
    assert wait_for(lambda: any(o[0] == "close" for o in box.objects))
    _, _, ev, objs, ended = box.take()
    assert ev == ([1234], ["WARN"], ["board disconnected"])
    assert objs == [("close",)] and not ended
    # close came after the parent's last rows: one take has them all, no call's lag
    assert _bodies(box) == [bytes([k]) * 12 for k in range(3)]


def test_end_of_input_takes_what_the_ring_still_holds(inbox) -> None:  # type: ignore[no-untyped-def]
    box, ring, w_fd, _ = inbox
    box.take()
    for k in range(4):
        assert ring.put(_raw(k))
    os.close(w_fd)                              # the daemon is gone
    assert wait_for(lambda: box.ended)
    *_, ended = box.take()
    assert ended
    assert _bodies(box) == [bytes([k]) * 12 for k in range(4)]
