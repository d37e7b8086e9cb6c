"""psn_daemon.client: what a controller relies on when reading the stream."""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest

from psn_daemon.client import (
    DATAGRAM_V1,
    DATAGRAM_V2,
    DATAGRAM_V3,
    EstimateClient,
    GapCounter,
    StreamFormatError,
    StreamTimeoutError,
    decode,
)
from psn_daemon.errors import PsnError
from psn_daemon.messages import Estimate, EstimateFlag, Health, ObjectClass, TrackState
from psn_daemon.sinks.udp_stream import encode


def _datagram(seq: int = 1, index: int = 0, track: TrackState = TrackState.TRACKING) -> bytes:
    import numpy as np
    return encode(Estimate(seq=seq, t_board_us=5, t_host_ns=6, x=np.zeros(5), P=np.eye(5), nis=0.5,
                           n_used=2, health=Health.OK, flags=EstimateFlag.NONE, index=index,
                           track=track, track_age_s=0.25))


def _send(port: int, data: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, ("127.0.0.1", port))


@pytest.mark.parametrize(("mutate", "needle"), [
    (lambda d: b"XXXX" + d[4:], "bad magic"),
    (lambda d: d[:4] + struct.pack("<H", 5) + d[6:], "version 5"),
    (lambda d: d[:-8], "expected 336"),
    (lambda d: d[:4] + struct.pack("<H", 3) + d[6:], "expected 312"),
    (lambda d: d[:4] + struct.pack("<H", 2) + d[6:], "expected 296"),
    (lambda d: d[:4] + struct.pack("<H", 1) + d[6:], "expected 288"),
    (lambda d: d[:5], "too short"),
    (lambda d: d[:14] + bytes([9]) + d[15:], "unknown health"),
    (lambda d: d[:296] + bytes([7]) + d[297:], "unknown track state value 7"),
    (lambda d: d[:297] + bytes([9]) + d[298:], "unknown object class value 9"),
])
def test_malformed_datagrams_raise_a_clear_format_error(mutate, needle: str) -> None:
    with pytest.raises(StreamFormatError, match=needle):
        decode(mutate(_datagram()))


def test_recv_raises_format_error_and_iter_does_too() -> None:
    with EstimateClient(port=0) as c:
        _send(c.port, b"PSNE" + struct.pack("<HH", 9, 312) + bytes(304))
        with pytest.raises(StreamFormatError, match="version 9"):
            c.recv(timeout_s=1.0)
        _send(c.port, b"hello")
        with pytest.raises(StreamFormatError):
            next(c.iter(timeout_s=1.0))


def test_recv_times_out_with_a_timeout_error_and_iter_ends_quietly() -> None:
    with EstimateClient(port=0) as c:
        t0 = time.monotonic()
        with pytest.raises(StreamTimeoutError) as ei:
            c.recv(timeout_s=0.2)
        dt = time.monotonic() - t0
        assert 0.18 <= dt < 1.0
        assert isinstance(ei.value, TimeoutError) and isinstance(ei.value, PsnError)
        assert str(c.port) in str(ei.value)
        _send(c.port, _datagram(11))
        _send(c.port, _datagram(12))
        t0 = time.monotonic()
        assert [e.seq for e in c.iter(timeout_s=0.2)] == [11, 12]
        assert time.monotonic() - t0 < 1.0


def test_recv_stamps_the_client_receive_time_on_the_daemon_clock() -> None:
    with EstimateClient(port=0) as c:
        t0 = time.monotonic_ns()
        _send(c.port, _datagram())
        e = c.recv(1.0)
        assert t0 <= e.t_recv_ns <= time.monotonic_ns()


def test_port_in_use_is_an_os_error_and_close_is_idempotent() -> None:
    with EstimateClient(port=0) as a:
        with pytest.raises(OSError):
            EstimateClient(port=a.port)
        a.close()


def test_timeout_zero_polls_none_waits_and_a_stream_estimate_is_an_estimate() -> None:
    with EstimateClient(port=0) as c:
        t0 = time.monotonic()
        with pytest.raises(StreamTimeoutError):
            c.recv(timeout_s=0)             # nothing queued: at once, not a BlockingIOError
        with pytest.raises(StreamTimeoutError):
            c.recv(timeout_s=-1.0)          # a deadline already past is the same
        assert time.monotonic() - t0 < 0.1
        _send(c.port, _datagram(7))
        e = c.recv(timeout_s=None)          # blocking until it arrives
        assert e.seq == 7
        _send(c.port, _datagram(8))
        time.sleep(0.05)
        assert c.recv(timeout_s=0).seq == 8  # timeout 0 with a datagram queued returns it
        # The decoded datagram is the daemon's Estimate plus the stream's own fields.
        assert isinstance(e, Estimate)
        assert e.t_board_s == 5 * 1e-6 and e.t_host_ns == 6 and e.version == 4
        assert e.P.shape == (5, 5) and not e.P.flags.writeable


def test_version_1_and_2_datagrams_decode_with_no_track_state() -> None:
    v4 = _datagram(seq=9, index=77, track=TrackState.ACQUIRING)
    v3 = v4[:4] + struct.pack("<HH", 3, DATAGRAM_V3.size) + v4[8:DATAGRAM_V3.size]
    v2 = v4[:4] + struct.pack("<HH", 2, DATAGRAM_V2.size) + v4[8:DATAGRAM_V2.size]
    v1 = v4[:4] + struct.pack("<HH", 1, DATAGRAM_V1.size) + v4[8:DATAGRAM_V1.size]
    e1, e2, e3 = decode(v1), decode(v2), decode(v3)
    assert [(e.version, e.index) for e in (e1, e2, e3)] == [(1, -1), (2, 77), (3, 77)]
    assert e1.seq == e2.seq == e3.seq == 9 and e1.nis == e2.nis == e3.nis == 0.5
    assert e1.x.tobytes() == e3.x.tobytes() and e1.P.tobytes() == e3.P.tobytes()
    # An older daemon has no supervisor: its state is never presented as a lock.
    assert e1.track is None and e2.track is None and e3.track is TrackState.ACQUIRING
    assert math.isnan(e1.track_age_s) and math.isnan(e2.track_age_s) and e3.track_age_s == 0.25


def test_index_reveals_exactly_the_lost_datagrams_whatever_seq_does() -> None:
    # Board seq steps by 2 or 3 between estimates (SIM_TRUTH, STATUS, LOG in between);
    # index steps by 1, so only the real losses (indices 3 and 6, 7) count.
    seqs = [10, 12, 15, 17, 19, 22, 24, 26, 28]
    indices = [0, 1, 2, 4, 5, 8, 9, 10, 11]
    g = GapCounter()
    missing = [g.add(decode(_datagram(s, i))) for s, i in zip(seqs, indices, strict=True)]
    assert missing == [0, 0, 0, 1, 0, 2, 0, 0, 0] and g.lost == 3 and g.restarts == 0
    assert g.add(decode(_datagram(3, 0))) == 0 and g.restarts == 1  # a restarted daemon


def test_version_4_carries_the_recognition_and_older_versions_read_as_unknown() -> None:
    import numpy as np
    est = Estimate(seq=3, t_board_us=5, t_host_ns=6, x=np.zeros(5), P=np.eye(5), nis=0.5,
                   n_used=4, health=Health.OK, flags=EstimateFlag.NONE, index=2,
                   track=TrackState.TRACKING, track_age_s=1.5, object_class=ObjectClass.PLANE,
                   object_p=0.875, size=-0.125, size_sigma=0.0625)
    v4 = encode(est)
    got = decode(v4)
    assert (got.object_class, got.object_p, got.size, got.size_sigma) == \
        (ObjectClass.PLANE, 0.875, -0.125, 0.0625)
    assert v4[297] == 2 and v4[298:304] == bytes(6)
    v3 = v4[:4] + struct.pack("<HH", 3, DATAGRAM_V3.size) + v4[8:DATAGRAM_V3.size]
    v3 = v3[:297] + bytes(1) + v3[298:]        # a version 3 daemon wrote zeros there
    old = decode(v3)
    assert old.object_class is ObjectClass.UNKNOWN and old.track is TrackState.TRACKING
    assert math.isnan(old.object_p) and math.isnan(old.size) and math.isnan(old.size_sigma)
