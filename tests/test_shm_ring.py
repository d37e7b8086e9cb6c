"""The shared-memory ring between the loop and the rerun logger process: every record arrives
once, whole and in order, across the wrap-around, and a full ring refuses a record instead of
overwriting one the reader has not taken."""

from __future__ import annotations

import os
import random

from psn_daemon.viz.ring import ShmRing


def _pair(capacity: int) -> tuple[ShmRing, ShmRing]:
    w = ShmRing.create(capacity)
    return w, ShmRing(os.dup(w.fd), capacity)   # the reader maps the same memory, as the child


def test_random_interleaving_delivers_every_accepted_byte_in_order() -> None:
    w, r = _pair(100)
    rng = random.Random(1)
    sent, got = bytearray(), bytearray()
    refused = 0
    for k in range(20_000):
        if rng.random() < 0.6:
            parts = [bytes([k % 251]) * rng.randint(0, 9) for _ in range(rng.randint(1, 3))]
            if w.put(b"".join(parts)):
                sent += b"".join(parts)
            else:
                refused += 1
        else:
            got += r.take()
    got += r.take_all()
    assert got == sent and len(sent) > 50_000      # many wrap-arounds
    assert refused > 0                              # the ring did fill up at times
    w.close()
    r.close()


def test_full_ring_refuses_whole_records_and_take_frees_room_a_call_late() -> None:
    w, r = _pair(64)
    assert w.put(b"a" * 40)
    assert not w.put(b"b" * 30)                 # does not fit: nothing of it is written
    assert w.put(b"c" * 24)                     # exactly fills it
    assert w.free() == 0
    assert r.take() == b""                      # the first call only notes the head ...
    assert r.take() == b"a" * 40 + b"c" * 24    # ... the second takes what was below it
    assert w.free() == 0                        # freed only by the reader's next call
    assert r.take() == b""
    assert w.free() == 64
    assert w.put(b"d" * 50)                     # wraps around the end
    assert r.take_all() == b"d" * 50
    w.close()
    r.close()
