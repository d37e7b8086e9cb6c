"""Controller stream: every estimate goes out as one UDP datagram to each destination.

The datagram layout (336 bytes, little-endian, versioned) is defined once in
:mod:`psn_daemon.client` and documented in docs/controller-stream.md.

The send happens inline in the real-time loop, because handing the estimate to a thread would
cost more latency than the send itself: the datagram is packed into a preallocated buffer
(a struct header plus one numpy copy of x, P and nis) and sent with one non-blocking ``send``
per destination, each on its own socket connected once at start-up: a connected socket keeps
its route, so a ``send`` skips the address parsing and route lookup that make ``sendto`` several
times dearer (tools/bench_zenoh.py measures both; the end-to-end latency is in
docs/benchmarks.md). A destination the kernel will not connect to (a broadcast address, which
needs SO_BROADCAST; no route yet) is sent to with ``sendto`` on an unconnected socket instead,
where each send fails or succeeds as it would have.

A failed send (ENOBUFS, EAGAIN when the socket buffer is full, EACCES, a network down...) is
counted per destination and logged once per destination and errno; it never raises into the
loop. A connected socket also reports an ICMP "port unreachable" of an earlier datagram (nothing
listens at the destination) as ECONNREFUSED on a later send, which then sends nothing: that is
counted the same way, and the datagram is sent again at once (the report is consumed), so a
controller that starts listening gets every estimate from then on.
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from psn_daemon.client import (
    DATAGRAM,
    FLOATS_OFFSET,
    HEADER,
    INDEX_OFFSET,
    MAGIC,
    N_FLOATS,
    TAIL,
    VERSION,
)
from psn_daemon.config.stream import Destination, StreamConfig
from psn_daemon.errors import ConfigError
from psn_daemon.messages import Estimate
from psn_daemon.sinks.base import Sink

log = logging.getLogger(__name__)

_U32 = 0xFFFFFFFF
_U64 = 0xFFFFFFFFFFFFFFFF


class DatagramPacker:
    """Packs estimates into one reusable datagram buffer (not thread-safe; one per sender).

    The header is one ``struct.pack_into``; x, P and nis are three copies into a float64 view of
    the buffer (cheaper than passing 31 floats through ``struct``); ``index``, ``track``, the
    recognition and ``track_age_s`` one more ``pack_into`` (which writes the reserved bytes as
    zeros).
    ``flags`` and ``health`` go through ``int()`` before masking: ``&`` on an ``IntFlag``
    builds a new flag member, ten times the cost of the int operation.
    """

    def __init__(self) -> None:
        self.buf = bytearray(DATAGRAM.size)
        self._floats = np.frombuffer(self.buf, dtype="<f8", count=N_FLOATS, offset=FLOATS_OFFSET)
        self._x = self._floats[0:5]
        self._p = self._floats[5:30].reshape(5, 5)
        self._tail = partial(TAIL.pack_into, self.buf, INDEX_OFFSET)
        self._head = partial(HEADER.pack_into, self.buf, 0, MAGIC, VERSION, DATAGRAM.size)

    def pack(self, est: Estimate, t_send_ns: int) -> bytearray:
        """Fill the buffer from ``est``; returns the buffer itself (valid until the next call)."""
        n_used = est.n_used
        self._head(est.seq & _U32, int(est.flags) & 0xFFFF, int(est.health) & 0xFF,
                   n_used if n_used < 255 else 255, est.t_board_us & _U64, est.t_host_ns & _U64,
                   t_send_ns & _U64)
        self._x[:] = est.x
        self._p[:] = est.P
        self._floats[30] = est.nis
        self._tail(est.index & _U64, est.track, est.object_class, est.track_age_s, est.object_p,
                   est.size, est.size_sigma)
        return self.buf


def encode(est: Estimate, t_send_ns: int = 0) -> bytes:
    """One estimate as a datagram (a fresh ``bytes``); used by the recorder and tests."""
    return bytes(DatagramPacker().pack(est, t_send_ns))


@dataclass
class DestinationStats:
    """Counters of one destination."""

    dest: Destination
    address: tuple[Any, ...]
    sent: int = 0
    errors: int = 0
    errors_by_errno: dict[int, int] = field(default_factory=dict)
    #: sent through a connected socket (False: ``sendto``, the kernel would not connect)
    connected: bool = False


class UdpStreamSink(Sink):
    """Sends each estimate to every destination; see the module docstring.

    :param destinations: where to send; names are resolved here, once.
    :param sndbuf_bytes: socket send buffer to ask for (absorbs a slow receiver's bursts).
    :raises ConfigError: a destination does not resolve.
    """

    name = "stream"

    def __init__(self, destinations: tuple[Destination, ...], *,
                 sndbuf_bytes: int = 1024 * 1024) -> None:
        self._packer = DatagramPacker()
        self._last: Estimate | None = None      # the estimate the packer's buffer holds
        self._sndbuf = sndbuf_bytes
        #: every socket this sink opened: one connected per destination, plus one unconnected
        #: per address family for the destinations that could not be connected
        self._socks: list[socket.socket] = []
        self._unconnected: dict[int, socket.socket] = {}
        self.stats: list[DestinationStats] = []
        self._logged: set[tuple[int, int]] = set()
        self._targets: list[tuple[Callable[[bytearray], int], DestinationStats]] = []
        self._closed = False
        try:
            for d in destinations:
                family, addr = _resolve(d)
                st = DestinationStats(d, addr)
                self.stats.append(st)
                self._targets.append((self._sender(family, addr, st), st))
        except BaseException:
            self.close()
            raise
        log.info("controller stream to %s", ", ".join(str(d) for d in destinations))

    def _socket(self, family: int) -> socket.socket:
        sock = socket.socket(family, socket.SOCK_DGRAM)
        self._socks.append(sock)
        if self._sndbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
        sock.setblocking(False)
        return sock

    def _sender(self, family: int, addr: tuple[Any, ...],
                st: DestinationStats) -> Callable[[bytearray], int]:
        """The call that sends one datagram to ``addr``: a connected socket's ``send``, or an
        unconnected socket's ``sendto`` where the kernel refuses to connect."""
        sock = self._socket(family)
        try:
            sock.connect(addr)
            st.connected = True
            return sock.send
        except OSError as exc:
            self._socks.remove(sock)
            sock.close()
            code = exc.errno if exc.errno is not None else -1
            log.info("stream to %s: cannot connect a socket (%s: %s); sending with sendto",
                     st.dest, errno.errorcode.get(code, str(code)), exc.strerror or exc)
        plain = self._unconnected.get(family)
        if plain is None:
            plain = self._socket(family)
            plain.bind(("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0))
            self._unconnected[family] = plain
        return partial(_sendto, plain.sendto, addr)

    def wire_of(self, est: Estimate) -> bytearray | None:
        """This estimate's datagram if it is the one just sent (the buffer is reused by the
        next estimate), else None: a later sink in the same loop step can forward the bytes
        instead of packing the estimate again."""
        return self._packer.buf if self._last is est else None

    @property
    def n_sent(self) -> int:
        """Datagrams sent, summed over destinations."""
        return sum(s.sent for s in self.stats)

    @property
    def n_errors(self) -> int:
        """Failed sends, summed over destinations."""
        return sum(s.errors for s in self.stats)

    def on_estimate(self, est: Estimate, detail: object = None) -> None:
        if self._closed:
            return
        buf = self._packer.pack(est, time.monotonic_ns())
        self._last = est
        for i, (send, st) in enumerate(self._targets):
            try:
                send(buf)
                st.sent += 1
            except OSError as exc:
                self._count_error(i, st, exc)
                if exc.errno == errno.ECONNREFUSED:
                    # an earlier datagram's ICMP report, consumed by this failed send: this
                    # datagram was not sent, and sending it again finds the socket clear
                    try:
                        send(buf)
                        st.sent += 1
                    except OSError as again:
                        self._count_error(i, st, again)

    def _count_error(self, i: int, st: DestinationStats, exc: OSError) -> None:
        code = exc.errno if exc.errno is not None else -1
        st.errors += 1
        st.errors_by_errno[code] = st.errors_by_errno.get(code, 0) + 1
        if (i, code) not in self._logged:
            self._logged.add((i, code))
            name = errno.errorcode.get(code, str(code))
            if code == errno.ECONNREFUSED:
                log.warning("stream to %s: nothing listens there (ECONNREFUSED for an earlier "
                            "datagram); sending on, counting further refusals silently", st.dest)
                return
            log.warning("stream to %s: send failed (%s: %s); counting further %s errors silently",
                        st.dest, name, exc.strerror or exc, name)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for sock in self._socks:
            sock.close()
        if self.stats:
            log.info("controller stream closed: %s", "; ".join(
                f"{s.dest}: {s.sent} sent, {s.errors} failed" + (
                    f" ({n} refused: nothing listened)"
                    if (n := s.errors_by_errno.get(errno.ECONNREFUSED)) else "")
                for s in self.stats))


def _sendto(sendto: Callable[[bytearray, tuple[Any, ...]], int], addr: tuple[Any, ...],
            buf: bytearray) -> int:
    return sendto(buf, addr)


def _resolve(d: Destination) -> tuple[int, tuple[Any, ...]]:
    try:
        infos = socket.getaddrinfo(d.host, d.port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ConfigError(f"stream destination {d} does not resolve ({exc.strerror})",
                          key="stream.destinations") from exc
    # Prefer IPv4 when a name has both, so that 'localhost' meets a client bound to 127.0.0.1.
    infos.sort(key=lambda i: 0 if i[0] == socket.AF_INET else 1)
    family, _, _, _, addr = infos[0]
    return int(family), tuple(addr)


def create(cfg: Any, args: Any = None) -> UdpStreamSink | None:
    """Registry factory: the stream sink from ``cfg.sections['stream']``, or None if disabled.

    ``args.no_stream`` (if the CLI defines it) turns the stream off.
    """
    sc: StreamConfig = cfg.sections.get("stream") or StreamConfig()
    if not sc.enabled or getattr(args, "no_stream", False):
        log.info("controller stream disabled")
        return None
    return UdpStreamSink(sc.destinations)
