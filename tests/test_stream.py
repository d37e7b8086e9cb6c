"""Controller stream: the `stream:` config, the datagram layout, and the sink's send path."""

from __future__ import annotations

import errno
import logging
import math
import socket
import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from psn_daemon.client import DATAGRAM, EstimateClient, decode
from psn_daemon.config.stream import DEFAULT_STREAM_PORT, Destination, StreamConfig, parse_stream
from psn_daemon.config.validate import Node
from psn_daemon.errors import ConfigError
from psn_daemon.messages import Estimate, EstimateFlag, Health, ObjectClass, TrackState
from psn_daemon.sinks.udp_stream import UdpStreamSink, encode


def make_est(seq: int, *, nis: float = 2.5, track: TrackState = TrackState.TRACKING,
             track_age_s: float = 0.75) -> Estimate:
    rng = np.random.default_rng(seq)
    a = rng.normal(size=(5, 5))
    return Estimate(seq=seq, t_board_us=1_000_000 + 1000 * seq, t_host_ns=time.monotonic_ns(),
                    x=rng.normal(size=5) * 100, P=a @ a.T, nis=nis, n_used=4,
                    health=Health.WARN, flags=EstimateFlag.GATED | EstimateFlag.SEQ_GAP,
                    index=1000 + seq, track=track, track_age_s=track_age_s,
                    object_class=ObjectClass.CYLINDER, object_p=0.96875, size=20.0 + seq,
                    size_sigma=0.25)


# -- config --------------------------------------------------------------------------------------

def test_stream_section_defaults_to_loopback() -> None:
    assert parse_stream(Node({}, "c.yaml", "stream")) == StreamConfig()
    assert StreamConfig().destinations == (Destination("127.0.0.1", DEFAULT_STREAM_PORT),)


def test_stream_section_parses_destinations() -> None:
    sc = parse_stream(Node({"destinations": ["10.0.0.2:5000", "[::1]:5001", 5002, "ctl.local:9"]},
                           "c.yaml", "stream"))
    assert sc.destinations == (Destination("10.0.0.2", 5000), Destination("::1", 5001),
                               Destination("127.0.0.1", 5002), Destination("ctl.local", 9))
    assert str(sc.destinations[1]) == "[::1]:5001"


@pytest.mark.parametrize(("value", "needle"), [
    ({"destinations": ["localhost"]}, "expected host:port"),
    ({"destinations": ["localhost:0"]}, "between 1 and 65535"),
    ({"destinations": ["localhost:http"]}, "expected a port number"),
    ({"destinations": ["::1:5000"]}, "in brackets"),
    ({"destinations": []}, "at least 1"),
    ({"destinations": ["a:1", "a:1"]}, "duplicate"),
    ({"enabled": "yes"}, "true or false"),
    ({"destination": ["a:1"]}, "did you mean 'destinations'"),
])
def test_stream_section_rejects_bad_input_naming_the_key(value: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle) as ei:
        parse_stream(Node(value, "c.yaml", "stream"))
    assert "c.yaml: stream" in str(ei.value)


def test_stream_section_loads_through_the_config_loader() -> None:
    from pathlib import Path

    from psn_daemon.config import loads_config
    root = Path(__file__).resolve().parent.parent
    text = (root / "config" / "psn4.yaml").read_text()
    text += "\nstream:\n  destinations: [127.0.0.1:6000]\n"
    cfg = loads_config(text, base_dir=root / "config")
    assert cfg.sections["stream"].destinations == (Destination("127.0.0.1", 6000),)


# -- datagram layout -----------------------------------------------------------------------------

def test_datagram_layout_is_the_documented_little_endian_struct() -> None:
    est = make_est(7, track=TrackState.LOST, track_age_s=0.125)
    data = encode(est, t_send_ns=123456789)
    assert len(data) == DATAGRAM.size == 336
    assert data[0:4] == b"PSNE"
    assert struct.unpack_from("<HHI", data, 4) == (4, 336, 7)
    assert struct.unpack_from("<HBB", data, 12) == (int(est.flags), int(Health.WARN), 4)
    assert struct.unpack_from("<QQQ", data, 16) == (est.t_board_us, est.t_host_ns, 123456789)
    assert struct.unpack_from("<5d", data, 40) == tuple(est.x)
    assert struct.unpack_from("<25d", data, 80) == tuple(est.P.ravel())
    assert struct.unpack_from("<d", data, 280) == (est.nis,)
    assert struct.unpack_from("<Q", data, 288) == (est.index,)
    assert data[296] == 3 and data[297] == int(est.object_class)   # LOST, its class
    assert data[298:304] == bytes(6)                                  # reserved bytes zero
    assert struct.unpack_from("<d", data, 304) == (0.125,)
    assert struct.unpack_from("<3d", data, 312) == (est.object_p, est.size, est.size_sigma)


@pytest.mark.parametrize("track", list(TrackState))
def test_every_track_state_and_its_age_roundtrip(track: TrackState) -> None:
    got = decode(encode(make_est(2, track=track, track_age_s=12345.678901)))
    assert got.track is track and got.track_age_s == 12345.678901


def test_a_no_object_estimate_reaches_the_controller_as_nan_with_its_state() -> None:
    nan = np.full(5, math.nan)
    est = Estimate(seq=1, t_board_us=10, t_host_ns=11, x=nan, P=np.full((5, 5), math.nan),
                   nis=math.nan, n_used=0, health=Health.OK, flags=EstimateFlag.NO_UPDATE,
                   track=TrackState.NO_OBJECT, track_age_s=3.5)
    got = decode(encode(est))
    assert got.track is TrackState.NO_OBJECT and got.track_age_s == 3.5
    assert np.isnan(got.x).all() and np.isnan(got.P).all() and got.n_used == 0


def test_decode_roundtrips_every_field_bit_for_bit() -> None:
    est = make_est(3, nis=math.nan)
    got = decode(encode(est, t_send_ns=42), t_recv_ns=43)
    assert (got.seq, got.t_board_us, got.t_host_ns, got.t_send_ns, got.t_recv_ns) == \
        (3, est.t_board_us, est.t_host_ns, 42, 43)
    assert np.array_equal(got.x, est.x) and np.array_equal(got.P, est.P)
    assert got.P.shape == (5, 5) and math.isnan(got.nis)
    assert got.health is Health.WARN and got.flags == est.flags and got.n_used == 4
    assert got.index == est.index and got.version == 4
    assert got.track is TrackState.TRACKING and got.track_age_s == 0.75
    assert got.object_class is ObjectClass.CYLINDER and got.object_p == 0.96875
    assert got.size == 23.0 and got.size_sigma == 0.25
    with pytest.raises(ValueError):
        got.x[0] = 1.0  # read-only: a controller cannot corrupt a shared estimate


# -- the sink ------------------------------------------------------------------------------------

def test_sink_sends_each_estimate_to_every_destination() -> None:
    with EstimateClient(port=0) as a, EstimateClient(port=0) as b:
        sink = UdpStreamSink((Destination("127.0.0.1", a.port), Destination("localhost", b.port)))
        for seq in range(5):
            sink.on_estimate(make_est(seq))
        sink.close()
        sink.close()  # idempotent
        for c in (a, b):
            got = list(c.iter(timeout_s=0.3))
            assert [e.seq for e in got] == list(range(5))
            assert np.array_equal(got[-1].x, make_est(4).x)
            assert all(e.t_send_ns >= e.t_host_ns for e in got)
        assert sink.n_sent == 10 and sink.n_errors == 0


def test_the_sent_datagram_is_offered_for_that_estimate_only() -> None:
    """A later sink of the same step (rerun) may forward the bytes just sent, and never a
    previous estimate's: the buffer is reused."""
    with EstimateClient(port=0) as c:
        sink = UdpStreamSink((Destination("127.0.0.1", c.port),))
        e1, e2 = make_est(1), make_est(2)
        assert sink.wire_of(e1) is None                    # nothing sent yet
        sink.on_estimate(e1)
        wire = sink.wire_of(e1)
        assert wire is not None and decode(bytes(wire)).seq == 1
        assert sink.wire_of(e2) is None and sink.wire_of(make_est(1)) is None   # identity
        sink.on_estimate(e2)
        assert sink.wire_of(e1) is None and decode(bytes(sink.wire_of(e2))).seq == 2
        got = list(c.iter(timeout_s=0.3))
        assert bytes(wire)[:16] == encode(e2)[:16] and [e.seq for e in got] == [1, 2]
        sink.close()


def test_send_errors_are_counted_and_logged_once_never_raised(caplog: pytest.LogCaptureFixture
                                                              ) -> None:
    # The limited broadcast address without SO_BROADCAST: sendto fails with EACCES every time.
    with EstimateClient(port=0) as good:
        sink = UdpStreamSink((Destination("255.255.255.255", 9), Destination("127.0.0.1", good.port)))
        with caplog.at_level(logging.WARNING, logger="psn_daemon.sinks.udp_stream"):
            for seq in range(20):
                sink.on_estimate(make_est(seq))
        bad, ok = sink.stats
        assert bad.errors == 20 and bad.sent == 0 and ok.sent == 20
        assert len([r for r in caplog.records if "send failed" in r.message]) == 1
        assert len(list(good.iter(timeout_s=0.3))) == 20  # the failing one does not block the other
        sink.close()


def test_unresolvable_destination_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="does not resolve"):
        UdpStreamSink((Destination("no-such-host.invalid", 5000),))


def test_factory_honours_enabled_flag() -> None:
    from types import SimpleNamespace

    from psn_daemon.sinks.udp_stream import create
    off = SimpleNamespace(sections={"stream": StreamConfig(enabled=False)})
    assert create(off, None) is None
    on = SimpleNamespace(sections={"stream": StreamConfig(destinations=(Destination("127.0.0.1", 9),))})
    sink = create(on, None)
    assert isinstance(sink, UdpStreamSink)
    sink.close()


CHILD = textwrap.dedent("""
    import sys
    from psn_daemon.client import EstimateClient
    with EstimateClient(port=0) as c:
        print(c.port, flush=True)
        seqs = [e.seq for e in c.iter(timeout_s=2.0)]
    print(" ".join(map(str, seqs)), flush=True)
""")


def test_a_client_in_another_process_receives_every_estimate_in_order() -> None:
    n = 3000
    child = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        port = int(child.stdout.readline())
        sink = UdpStreamSink((Destination("127.0.0.1", port),))
        for seq in range(n):
            sink.on_estimate(_with_seq(seq))
            if seq % 100 == 99:
                time.sleep(0.01)  # ~10 kHz in bursts of 100: faster than the board, not a flood
        sink.close()
        out, _ = child.communicate(timeout=20)
    finally:
        child.kill()
    assert [int(s) for s in out.split()] == list(range(n))


_BASE = make_est(1)


def _with_seq(seq: int) -> Estimate:
    return Estimate(seq=seq, t_board_us=1000 * seq, t_host_ns=time.monotonic_ns(), x=_BASE.x,
                    P=_BASE.P, nis=_BASE.nis, n_used=4, health=Health.OK, flags=EstimateFlag.NONE)


def test_socket_is_non_blocking() -> None:
    sink = UdpStreamSink((Destination("127.0.0.1", 9),))
    socks = list(sink._socks)
    assert socks and all(s.gettimeout() == 0.0 and s.getsockname()[1] != 0 for s in socks)
    assert all(s.type == socket.SOCK_DGRAM for s in socks)
    sink.close()
    assert all(s.fileno() == -1 for s in socks)   # closed


def test_each_destination_has_its_own_connected_socket() -> None:
    with EstimateClient(port=0) as a, EstimateClient(port=0) as b:
        sink = UdpStreamSink((Destination("127.0.0.1", a.port), Destination("127.0.0.1", b.port)))
        assert all(st.connected for st in sink.stats)
        peers = sorted(s.getpeername() for s in sink._socks)
        assert peers == sorted([("127.0.0.1", a.port), ("127.0.0.1", b.port)])
        sink.on_estimate(make_est(1))
        assert [e.seq for e in a.iter(timeout_s=0.3)] == [1] == [e.seq for e in b.iter(timeout_s=0.3)]
        sink.close()


def test_a_broadcast_destination_falls_back_to_sendto() -> None:
    # connect() to the limited broadcast address needs SO_BROADCAST, as sendto does: the
    # destination keeps an unconnected socket, and its sends fail (counted) as they did
    sink = UdpStreamSink((Destination("255.255.255.255", 9), Destination("127.0.0.1", 9)))
    bad, ok = sink.stats
    assert not bad.connected and ok.connected
    sink.on_estimate(make_est(1))
    assert bad.errors_by_errno == {errno.EACCES: 1} and ok.errors == 0
    sink.close()


def _closed_port() -> int:
    """A UDP port on 127.0.0.1 nothing listens on (just released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_refused_sends_are_counted_and_a_late_controller_gets_every_estimate(
        caplog: pytest.LogCaptureFixture) -> None:
    """Nothing listens: the ICMP port-unreachable of one datagram comes back as ECONNREFUSED on
    the connected socket's next send; it is counted and logged once, never raised, and the
    datagram is sent again, so once a controller listens it receives every estimate."""
    port = _closed_port()
    with EstimateClient(port=0) as good:
        sink = UdpStreamSink((Destination("127.0.0.1", port), Destination("127.0.0.1", good.port)))
        refused, ok = sink.stats
        assert refused.connected
        with caplog.at_level(logging.WARNING, logger="psn_daemon.sinks.udp_stream"):
            for seq in range(20):
                sink.on_estimate(make_est(seq))
                time.sleep(0.002)   # the ICMP report arrives between sends on loopback
        assert refused.errors > 0 and refused.errors_by_errno == {errno.ECONNREFUSED: refused.errors}
        assert refused.sent == 20 and ok.sent == 20 and ok.errors == 0
        assert len([r for r in caplog.records if "ECONNREFUSED" in r.message]) == 1
        assert [e.seq for e in good.iter(timeout_s=0.3)] == list(range(20))
        with EstimateClient(port=port) as late:
            for seq in range(20, 30):
                sink.on_estimate(make_est(seq))
                time.sleep(0.002)
            assert [e.seq for e in late.iter(timeout_s=0.3)] == list(range(20, 30))
        with caplog.at_level(logging.INFO, logger="psn_daemon.sinks.udp_stream"):
            sink.close()
        closing = [r.message for r in caplog.records if "controller stream closed" in r.message]
        assert len(closing) == 1 and f"({refused.errors} refused: nothing listened)" in closing[0]


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback on this host")
def test_ipv6_and_ipv4_destinations_are_connected_side_by_side() -> None:
    with EstimateClient(port=0, host="::1") as v6, EstimateClient(port=0) as v4:
        sink = UdpStreamSink((Destination("::1", v6.port), Destination("127.0.0.1", v4.port)))
        assert all(st.connected for st in sink.stats)
        assert {s.family for s in sink._socks} == {socket.AF_INET6, socket.AF_INET}
        for seq in range(3):
            sink.on_estimate(make_est(seq))
        for c in (v6, v4):
            assert [e.seq for e in c.iter(timeout_s=0.3)] == [0, 1, 2]
        sink.close()
