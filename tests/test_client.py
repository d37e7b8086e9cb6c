"""psn_daemon.client: what a controller relies on when reading the stream."""

from __future__ import annotations

import socket
import struct
import time

import pytest

from psn_daemon.client import (
    EstimateClient,
    StreamFormatError,
    StreamTimeoutError,
    decode,
)
from psn_daemon.errors import PsnError
from psn_daemon.messages import Estimate, EstimateFlag, Health
from psn_daemon.sinks.udp_stream import encode


def _datagram(seq: int = 1) -> bytes:
    import numpy as np
    return encode(Estimate(seq=seq, t_board_us=5, t_host_ns=6, x=np.zeros(5), P=np.eye(5), nis=0.5,
                           n_used=2, health=Health.OK, flags=EstimateFlag.NONE))


def _send(port: int, data: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, ("127.0.0.1", port))


@pytest.mark.parametrize(("mutate", "needle"), [
    (lambda d: b"XXXX" + d[4:], "bad magic"),
    (lambda d: d[:4] + struct.pack("<H", 2) + d[6:], "version 2"),
    (lambda d: d[:-8], "expected 288"),
    (lambda d: d[:5], "too short"),
    (lambda d: d[:14] + bytes([9]) + d[15:], "unknown health"),
])
def test_malformed_datagrams_raise_a_clear_format_error(mutate, needle: str) -> None:
    with pytest.raises(StreamFormatError, match=needle):
        decode(mutate(_datagram()))


def test_recv_raises_format_error_and_iter_does_too() -> None:
    with EstimateClient(port=0) as c:
        _send(c.port, b"PSNE" + struct.pack("<HH", 9, 288) + bytes(280))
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
        assert e.t_board_s == 5 * 1e-6 and e.t_host_ns == 6 and e.version == 1
        assert e.P.shape == (5, 5) and not e.P.flags.writeable
