"""Reader of the controller stream: one UDP datagram per estimate (format in docs/controller-stream.md).

Usage::

    from psn_daemon.client import EstimateClient
    from psn_daemon.messages import TrackState

    with EstimateClient(port=47600) as c:
        for est in c.iter(timeout_s=1.0):      # ends quietly after 1 s without a datagram
            if est.track is TrackState.TRACKING:   # act on a lock only
                print(est.seq, est.x[0], est.P[0, 0])

        est = c.recv(timeout_s=0.5)            # raises StreamTimeoutError after 0.5 s

A datagram with a wrong magic, an unknown version or a wrong length raises
:class:`StreamFormatError` (both from :meth:`EstimateClient.recv` and from
:meth:`EstimateClient.iter`), so that a controller never acts on a misread state. Versions 1 to
4 are read; the daemon sends version 4.

Track state (version 3): ``track`` is the supervisor's
:class:`~psn_daemon.messages.TrackState` and ``track_age_s`` the board time spent in it. Act on
``x`` and ``P`` only when ``track is TrackState.TRACKING``: while NO_OBJECT they are NaN, while
LOST the last lock, frozen (NaN when the track ended in a divergence), while ACQUIRING the best
hypothesis so far, not to be trusted. Versions 1 and 2 come from a daemon without a supervisor,
whose filter publishes whether or not an object is there: their ``track`` is None and
``track_age_s`` NaN, so a controller that gates on TRACKING does not act on them.

Recognition (version 4): ``object_class`` is what the object was recognised as
(:class:`~psn_daemon.messages.ObjectClass`: UNKNOWN unless ``track`` is TRACKING),
``object_p`` the most probable model's probability, ``size`` and ``size_sigma`` a cylinder's
radius (mm) or a flat surface's orientation (rad). Versions 1 to 3 read as UNKNOWN with NaN
probability and size.

Lost datagrams: ``index`` (version 2 on) counts the daemon's estimates, one per datagram, so a
datagram was lost exactly when ``index`` differs from the previous one + 1 (:class:`GapCounter`
does the bookkeeping). ``seq`` is the board's counter over every frame type (SAMPLES, SIM_TRUTH,
STATUS, LOG...), so consecutive estimates' ``seq`` normally steps by more than 1 and says
nothing about the stream.

This module is also the single definition of the datagram layout: the daemon's sink
(:mod:`psn_daemon.sinks.udp_stream`) and the recorder encode with :data:`DATAGRAM`.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from psn_daemon.config.stream import DEFAULT_STREAM_HOST, DEFAULT_STREAM_PORT
from psn_daemon.errors import PsnError
from psn_daemon.messages import Estimate, EstimateFlag, Health, ObjectClass, TrackState

log = logging.getLogger(__name__)

#: First four bytes of every datagram.
MAGIC = b"PSNE"
#: Format version the daemon sends; bumped on any change of the layout.
VERSION = 4
#: Versions :func:`decode` reads (1: without ``index``, 288 bytes; 2: without the track, 296;
#: 3: without the recognition, 312).
READ_VERSIONS = (1, 2, 3, 4)

#: The whole datagram, little-endian, 336 bytes, every field at a multiple of its size:
#:
#: ====== ==== ======== ========================================================
#: offset size type     field
#: ====== ==== ======== ========================================================
#: 0      4    char[4]  magic ``b"PSNE"``
#: 4      2    u16      version (4)
#: 6      2    u16      total length in bytes (336)
#: 8      4    u32      seq: the frame's board sequence number
#: 12     2    u16      flags: :class:`~psn_daemon.messages.EstimateFlag` bits
#: 14     1    u8       health: :class:`~psn_daemon.messages.Health` (0 OK .. 3 STALE)
#: 15     1    u8       n_used: sensors used in the update
#: 16     8    u64      t_board_us: board time of the frame, µs (unwrapped)
#: 24     8    u64      t_host_ns: host receive time of the frame, ns, CLOCK_MONOTONIC
#: 32     8    u64      t_send_ns: host time the datagram was sent, ns, CLOCK_MONOTONIC
#: 40     40   f64[5]   x = [q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]
#: 80     200  f64[25]  P, the 5×5 covariance, row-major
#: 280    8    f64      nis (NaN when no sensor was used)
#: 288    8    u64      index: the estimate's number in the daemon's output, 0, 1, 2, ... (one
#:                      per datagram, across reconnects and re-initialisations; restarts at 0
#:                      with the daemon)
#: 296    1    u8       track: :class:`~psn_daemon.messages.TrackState` (0 NO_OBJECT,
#:                      1 ACQUIRING, 2 TRACKING, 3 LOST)
#: 297    1    u8       object_class: :class:`~psn_daemon.messages.ObjectClass` (0 UNKNOWN,
#:                      1 CYLINDER, 2 PLANE, 3 CORNER)
#: 298    6    u8[6]    reserved, zero
#: 304    8    f64      track_age_s: board time spent in that state, s
#: 312    8    f64      object_p: probability of the most probable object model (NaN: none)
#: 320    8    f64      size: radius, mm (CYLINDER) or orientation, rad (PLANE); NaN if UNKNOWN
#: 328    8    f64      size_sigma: its sigma, same unit
#: ====== ==== ======== ========================================================
#:
#: Version 3 is the same up to ``track_age_s`` (312 bytes, byte 297 reserved), version 2 up to
#: ``index`` (296 bytes), version 1 up to ``nis`` (288 bytes).
DATAGRAM = struct.Struct("<4sHHIHBBQQQ5d25ddQBB6xdddd")
DATAGRAM_V3 = struct.Struct("<4sHHIHBBQQQ5d25ddQB7xd")
DATAGRAM_V2 = struct.Struct("<4sHHIHBBQQQ5d25ddQ")
DATAGRAM_V1 = struct.Struct("<4sHHIHBBQQQ5d25dd")
HEADER = struct.Struct("<4sHHIHBBQQQ")
#: Byte offset of ``x``; ``x``, ``P`` and ``nis`` are 31 contiguous little-endian f64.
FLOATS_OFFSET = HEADER.size
N_FLOATS = 31
#: Byte offset of ``index`` (u64), right after the floats.
INDEX_OFFSET = FLOATS_OFFSET + 8 * N_FLOATS
#: ``index``, ``track``, ``object_class`` (and the reserved bytes), ``track_age_s``,
#: ``object_p``, ``size`` and ``size_sigma``, from :data:`INDEX_OFFSET`.
TAIL = struct.Struct("<QBB6xdddd")
#: ``index``, ``track`` (and the reserved bytes) and ``track_age_s`` of version 3.
TAIL_V3 = struct.Struct("<QB7xd")
#: Byte offsets of ``track`` (u8), ``object_class`` (u8) and ``track_age_s`` (f64).
TRACK_OFFSET = INDEX_OFFSET + 8
CLASS_OFFSET = TRACK_OFFSET + 1
TRACK_AGE_OFFSET = TRACK_OFFSET + 8
#: The same layout as a numpy record, for reading many datagrams at once (``np.frombuffer``).
DATAGRAM_DTYPE = np.dtype([("magic", "S4"), ("version", "<u2"), ("size", "<u2"), ("seq", "<u4"),
                           ("flags", "<u2"), ("health", "u1"), ("n_used", "u1"),
                           ("t_board_us", "<u8"), ("t_host_ns", "<u8"), ("t_send_ns", "<u8"),
                           ("x", "<f8", (5,)), ("P", "<f8", (25,)), ("nis", "<f8"),
                           ("index", "<u8"), ("track", "u1"), ("object_class", "u1"),
                           ("reserved", "V6"), ("track_age_s", "<f8"), ("object_p", "<f8"),
                           ("object_size", "<f8"), ("object_size_sigma", "<f8")])
assert DATAGRAM.size == 336 == DATAGRAM_DTYPE.itemsize and FLOATS_OFFSET == 40
assert INDEX_OFFSET == 288 == DATAGRAM_V1.size and DATAGRAM_V2.size == 296 == TRACK_OFFSET
assert TRACK_AGE_OFFSET == 304 and INDEX_OFFSET + TAIL.size == DATAGRAM.size
assert DATAGRAM_V3.size == 312 == INDEX_OFFSET + TAIL_V3.size
_SIZES = {1: DATAGRAM_V1.size, 2: DATAGRAM_V2.size, 3: DATAGRAM_V3.size, 4: DATAGRAM.size}
_INDEX = struct.Struct("<Q")
_TRACKS = {int(s): s for s in TrackState}
_CLASSES = {int(c): c for c in ObjectClass}


class StreamFormatError(PsnError, ValueError):
    """A datagram is not a psn estimate of this format version (wrong magic, version, length)."""


class StreamTimeoutError(PsnError, TimeoutError):
    """No datagram arrived within the timeout."""


@dataclass(frozen=True, eq=False)
class StreamEstimate(Estimate):
    """One decoded datagram: the daemon's :class:`~psn_daemon.messages.Estimate` (same fields,
    units and ``t_board_s``; ``seq`` is the u32 on the wire; arrays are read-only), plus the
    stream's own times and version.

    :param t_send_ns: daemon's send time of this datagram, ns, ``time.monotonic_ns()`` clock
        (the clock of ``t_host_ns``).
    :param t_recv_ns: this client's receive time, ns, same clock (0 if not known).
    :param version: format version of the datagram.

    ``index`` is -1 for a version 1 datagram (which has no counter); ``track`` is None and
    ``track_age_s`` NaN for versions 1 and 2 (a daemon without a supervisor: not a lock);
    ``object_class`` UNKNOWN and ``object_p``, ``size``, ``size_sigma`` NaN before version 4.
    """

    t_send_ns: int
    t_recv_ns: int
    version: int = VERSION
    track: TrackState | None = field(default=None, kw_only=True)  # type: ignore[assignment]
    track_age_s: float = field(default=math.nan, kw_only=True)


def decode(data: bytes | bytearray | memoryview, t_recv_ns: int = 0) -> StreamEstimate:
    """Decode one datagram (version 1 to 4); raises :class:`StreamFormatError` if it is not
    one (an unknown health or track value included)."""
    if len(data) < 8:
        raise StreamFormatError(f"datagram of {len(data)} bytes is too short for a psn header")
    magic, version, length = struct.unpack_from("<4sHH", data, 0)
    if magic != MAGIC:
        raise StreamFormatError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}: not a psn stream")
    size = _SIZES.get(version)
    if size is None:
        raise StreamFormatError(
            f"stream format version {version}, this client reads versions "
            f"{', '.join(map(str, READ_VERSIONS))}: update psn_daemon on one side")
    if length != size or len(data) != size:
        raise StreamFormatError(f"version {version} datagram of {len(data)} bytes (header says "
                                f"{length}), expected {size}")
    _, _, _, seq, flags, health, n_used, t_board, t_host, t_send = HEADER.unpack_from(data, 0)
    floats = np.frombuffer(data, dtype="<f8", count=N_FLOATS, offset=FLOATS_OFFSET).astype(np.float64)
    floats.flags.writeable = False
    try:
        h = Health(health)
    except ValueError:
        raise StreamFormatError(f"unknown health value {health}") from None
    track: TrackState | None = None
    age = p = size = size_sigma = math.nan
    cls = ObjectClass.UNKNOWN
    if version >= 3:
        if version >= 4:
            index, code, ccode, age, p, size, size_sigma = TAIL.unpack_from(data, INDEX_OFFSET)
            c = _CLASSES.get(ccode)
            if c is None:
                raise StreamFormatError(f"unknown object class value {ccode}")
            cls = c
        else:
            index, code, age = TAIL_V3.unpack_from(data, INDEX_OFFSET)
        track = _TRACKS.get(code)
        if track is None:
            raise StreamFormatError(f"unknown track state value {code}")
    else:
        index = _INDEX.unpack_from(data, INDEX_OFFSET)[0] if version >= 2 else -1
    return StreamEstimate(seq=seq, t_board_us=t_board, t_host_ns=t_host, t_send_ns=t_send,
                          t_recv_ns=t_recv_ns, x=floats[0:5], P=floats[5:30].reshape(5, 5),
                          nis=float(floats[30]), n_used=n_used, health=h,
                          flags=EstimateFlag(flags), version=version, index=index, track=track,
                          track_age_s=age, object_class=cls, object_p=p, size=size,
                          size_sigma=size_sigma)


class GapCounter:
    """Counts datagrams lost between the ones a controller received, from ``index``.

    ``add(est)`` returns how many datagrams are missing right before ``est`` (0 normally).
    An ``index`` lower than the previous one + 1 is a restarted daemon (counted in
    :attr:`restarts`, not as a loss). Version 1 datagrams carry no counter and are not counted.
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.lost = 0
        self.restarts = 0

    def add(self, est: StreamEstimate) -> int:
        i = est.index
        if i < 0:
            return 0
        last, self.last = self.last, i
        if last is None:
            return 0
        if i <= last:
            self.restarts += 1
            return 0
        missing = i - last - 1
        self.lost += missing
        return missing


class EstimateClient:
    """Receive the daemon's estimates on a UDP port.

    :param port: UDP port to listen on (the daemon's ``stream.destinations`` entry).
    :param host: local address to bind, default loopback. ``"0.0.0.0"`` or ``"::"`` for all.
    :param rcvbuf_bytes: receive buffer to ask the kernel for (it may grant less); a large one
        absorbs bursts while the controller is busy. 0 keeps the system default.
    """

    def __init__(self, port: int = DEFAULT_STREAM_PORT, host: str = DEFAULT_STREAM_HOST,
                 *, rcvbuf_bytes: int = 4 * 1024 * 1024) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if rcvbuf_bytes:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            self._sock.bind((host, port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self._timeout: float | None = 0.0  # the socket's timeout as last set (0: non-blocking)
        self._buf = bytearray(65536)
        self.port: int = self._sock.getsockname()[1]
        self.n_received = 0

    # -- receiving ----------------------------------------------------------------------------

    def recv(self, timeout_s: float | None = 1.0) -> StreamEstimate:
        """The next estimate. Waits at most ``timeout_s`` (None: forever).

        :raises StreamTimeoutError: nothing arrived in time.
        :raises StreamFormatError: the datagram is not a psn estimate of this version.
        """
        n = self._recv_into(timeout_s)
        if n is None:
            raise StreamTimeoutError(f"no estimate on UDP port {self.port} within {timeout_s} s")
        t = time.monotonic_ns()
        self.n_received += 1
        return decode(memoryview(self._buf)[:n], t_recv_ns=t)

    def iter(self, timeout_s: float | None = 1.0) -> Iterator[StreamEstimate]:
        """Yield estimates as they arrive; **ends** (no exception) after ``timeout_s`` s of silence.

        :raises StreamFormatError: as :meth:`recv`.
        """
        while True:
            try:
                yield self.recv(timeout_s)
            except StreamTimeoutError:
                return

    def _recv_into(self, timeout_s: float | None) -> int | None:
        # The wait happens inside the socket call: with a timeout set, CPython polls and
        # receives in C (retrying EINTR with the time left), so no Python runs between the
        # datagram's arrival and its receive, and a datagram already queued costs no exception.
        t = None if timeout_s is None else max(0.0, timeout_s)
        if t != self._timeout:
            self._sock.settimeout(t)  # one ioctl, so only when it changes
            self._timeout = t
        try:
            return self._sock.recv_into(self._buf)
        except (TimeoutError, BlockingIOError):  # BlockingIOError: timeout 0, nothing queued
            return None

    # -- lifecycle ----------------------------------------------------------------------------

    def fileno(self) -> int:
        """The socket's descriptor, for callers that ``select`` on several sources."""
        return self._sock.fileno()

    def close(self) -> None:
        """Close the socket; idempotent."""
        self._sock.close()

    def __enter__(self) -> EstimateClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
