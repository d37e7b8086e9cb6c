"""Streaming decoder of the board's byte stream (no I/O).

:class:`StreamDecoder` takes byte chunks of any size and returns the frames completed so far.
Bad bytes never raise: they are counted in :class:`DecoderStats` and logged at DEBUG level. A
peer of another protocol version raises :class:`ProtocolVersionError` once it is a fact (see
:meth:`StreamDecoder.feed`); a single such frame is line noise. Sequence tracking and the board
clock are :mod:`firmware_protocol.clock` (re-exported here).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

from cobs import cobs

from .clock import BoardClock, SeqEvent, SeqTracker, TimestampUnwrapper, wrap_delta
from .commands import MESSAGE_CLASSES
from .errors import (
    CobsError,
    CrcError,
    FrameError,
    MalformedError,
    ProtocolVersionError,
    TruncatedError,
    UnknownTypeError,
)
from .framing import HEADER, MAX_ENCODED, Frame, decode_segment, salvage_bounded
from .messages import Info, Status

__all__ = [
    "VERSION_RUN",
    "BoardClock",
    "DecoderStats",
    "SeqEvent",
    "SeqTracker",
    "StreamDecoder",
    "TimestampUnwrapper",
    "wrap_delta",
]

log = logging.getLogger(__name__)

VERSION_RUN = 3
"""Consecutive well-formed frames of one foreign version that make a version mismatch a fact.

A damaged segment passes the CRC with probability 2**-16, and as a frame of a known type and
exactly its length with about 2**-22; three of them in a row, with no frame of this version in
between and the same version byte, come from noise with about 2**-66, while a board that
speaks another version sends that many within its first second (its NACK of GET_INFO and its
STATUS). An INFO of another version whose payload names the same version is a fact at once."""

_MIN_WIRE = HEADER.size + 2 + 1
"""Shortest COBS-encoded frame (header, CRC and one code byte): shorter segments are noise."""

_SALVAGE_CACHE = 64
"""Damaged segments whose salvage result is remembered (repeated noise is decoded once)."""


@dataclass(slots=True)
class DecoderStats:
    """Running counters of a :class:`StreamDecoder`. Event counters count damaged segments.

    :ivar frames: good frames returned (including salvaged ones).
    :ivar bytes: bytes fed.
    :ivar crc_errors: segments that were valid COBS but failed the CRC.
    :ivar cobs_errors: segments that were not valid COBS.
    :ivar truncated: COBS-valid segments shorter than header + CRC.
    :ivar oversize: runs of more than MAX_ENCODED bytes without a delimiter (only the last
        MAX_ENCODED bytes of such a run are decoded: a frame is never longer).
    :ivar garbage_bytes: bytes discarded as not part of any good or CRC-valid frame.
    :ivar recovered: good frames salvaged from inside damaged segments.
    :ivar seq_gaps: gap events (a forward jump of the sequence number by 2 to 2**16).
    :ivar lost_frames: total sequence numbers skipped (wrap-safe).
    :ivar seq_resets: sender restarts: seq 0 out of turn, or a STATUS whose uptime went back.
    :ivar seq_resyncs: re-anchorings on a run of out-of-order frames that count up by one.
    :ivar duplicates: frames repeating a recent sequence number with the same bytes (dropped).
    :ivar out_of_order: frames behind the last sequence number, or far ahead of it (dropped).
    :ivar unknown_types: CRC-valid frames of an unknown message type (dropped).
    :ivar malformed: CRC-valid frames whose payload is invalid for their type (dropped).
    :ivar version_mismatches: CRC-valid frames of another protocol version (noise unless
        :data:`VERSION_RUN` of them make it a fact).
    :ivar salvage_limited: damaged segments so dense with frame-like bytes that salvage
        examined only the part nearest the delimiter (its work bound).
    """

    frames: int = 0
    bytes: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    truncated: int = 0
    oversize: int = 0
    garbage_bytes: int = 0
    recovered: int = 0
    seq_gaps: int = 0
    lost_frames: int = 0
    seq_resets: int = 0
    seq_resyncs: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    unknown_types: int = 0
    malformed: int = 0
    version_mismatches: int = 0
    salvage_limited: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for diagnostics and logging)."""
        return asdict(self)


class StreamDecoder:
    """Incremental decoder: ``feed(chunk) -> list[Frame]`` for chunks of any size.

    Resynchronises on the next 0x00 after garbage; salvages intact frames from damaged segments
    (lost delimiter, noise burst merged with a frame), so each corruption costs only the frames
    it touched. Of a run of more than :data:`MAX_ENCODED` bytes without a delimiter only the
    last :data:`MAX_ENCODED` are decoded, so it holds at most that many pending bytes and the
    result does not depend on how the bytes were chunked. Duplicates and out-of-order frames
    (:class:`SeqTracker`) are counted and dropped; each frame returned carries its
    :class:`SeqEvent` in ``Frame.event``.

    :param raise_on_version_mismatch: raise :class:`ProtocolVersionError` once another protocol
        version is a fact (default). If False, such frames are only counted and dropped.
    """

    def __init__(self, *, raise_on_version_mismatch: bool = True) -> None:
        self.stats = DecoderStats()
        self.seq = SeqTracker()
        self.raise_on_version_mismatch = raise_on_version_mismatch
        self._pending = b""
        self._backlog = False
        self._run_over = False      # the pending run has already lost bytes (oversize counted)
        self._uptime: int | None = None    # the last STATUS's uptime_us
        self._foreign_ver = -1      # version byte of the current run of foreign frames
        self._foreign_run = 0
        self._cache: dict[bytes, tuple[list[tuple[int, int, Frame]], bool]] = {}

    @property
    def pending_bytes(self) -> int:
        """Bytes buffered while waiting for a delimiter."""
        return len(self._pending)

    def reset_sequence(self) -> None:
        """Forget the last sequence number, so the next frame starts a fresh count (no gap).

        Call it after (re)opening the port, so the jump is not counted as loss. (The board's
        counter runs on across START/STOP; no reset is needed there.)
        """
        self.seq.reset()
        self._uptime = None

    def reset(self) -> None:
        """Drop buffered bytes and the sequence state (after reopening the port); keeps stats."""
        self._pending = b""
        self._backlog = False
        self._run_over = False
        self._foreign_run = 0
        self.reset_sequence()

    def feed(self, chunk: bytes) -> list[Frame]:
        """Consume ``chunk`` and return the good frames it completed, in order.

        :raises ProtocolVersionError: the peer speaks another protocol version, as a fact: a
            well-formed INFO of that version, or :data:`VERSION_RUN` consecutive well-formed
            frames of it (and ``raise_on_version_mismatch``). A lone CRC-valid frame of another
            version is noise: counted in ``version_mismatches``, salvaged like any damaged
            segment, its seq never tracked. The decoder stays consistent: the offending frame
            is consumed and counted; frames decoded earlier in this call are in the exception's
            ``frames`` attribute; the bytes after it stay buffered, so ``feed(b"")`` (or the
            next chunk) carries on exactly where it stopped.
        """
        out: list[Frame] = []
        self._feed(chunk, out, None)
        return out

    def segments(self, chunk: bytes) -> list[tuple[bytes, list[Frame]]]:
        """Like :meth:`feed`, but per wire piece: ``[(piece, frames), ...]``.

        The pieces partition the bytes fed (each byte is in exactly one, once its segment is
        complete): a whole segment with its delimiter, or the oldest bytes of an overlong run
        when they are dropped (with no frames). A recorder keeps the pieces; feeding them back
        in any chunking gives the same frames. On :class:`ProtocolVersionError` the pieces
        completed before it (the offending one included) are in its ``pieces`` attribute.
        """
        pieces: list[tuple[bytes, list[Frame]]] = []
        self._feed(chunk, [], pieces)
        return pieces

    # -- internals ----------------------------------------------------------------------------

    def _feed(self, chunk: bytes, out: list[Frame],
              pieces: list[tuple[bytes, list[Frame]]] | None) -> None:
        st = self.stats
        st.bytes += len(chunk)
        chunk = bytes(chunk)
        if 0 not in chunk and not self._backlog:  # mid-frame: just buffer, no re-splitting
            self._pending += chunk
            if len(self._pending) > MAX_ENCODED:
                self._trim(pieces)
            return
        data = self._pending + chunk if self._pending else chunk
        self._backlog = False
        parts = data.split(b"\x00")
        self._pending = parts.pop()
        first_over = self._run_over
        self._run_over = False
        n0 = len(out)
        try:
            for i, part in enumerate(parts):
                if not part:                      # idle filler between delimiters
                    if pieces is not None:
                        pieces.append((b"\x00", []))
                    continue
                frames: list[Frame] = out if pieces is None else []
                seg = part
                if len(seg) > MAX_ENCODED:
                    # Only the last MAX_ENCODED bytes can hold the frame this delimiter ends.
                    cut = len(seg) - MAX_ENCODED
                    st.garbage_bytes += cut
                    if not (i == 0 and first_over):
                        st.oversize += 1
                    seg = seg[cut:]
                if pieces is not None:
                    pieces.append((part + b"\x00", frames))
                if len(seg) < _MIN_WIRE:
                    self._short(seg)
                    continue
                res = decode_segment(seg)
                if type(res) is Frame:
                    self._deliver(res, seg, frames)
                elif type(res) is ProtocolVersionError:
                    if self._foreign(seg, res) and self.raise_on_version_mismatch:
                        rest = parts[i + 1:]
                        if rest:
                            self._pending = b"\x00".join(rest) + b"\x00" + self._pending
                            self._backlog = True  # complete frames wait in _pending
                        res.frames = out[n0:] if pieces is None else [
                            f for _, fs in pieces for f in fs]
                        res.pieces = pieces or []
                        raise res
                    self._bad_segment(seg, res, frames)
                else:
                    self._bad_segment(seg, res, frames)
        finally:
            st.frames += (len(out) - n0 if pieces is None
                          else sum(len(fs) for _, fs in pieces))
            self._sync_stats()
        if len(self._pending) > MAX_ENCODED and not self._backlog:
            self._trim(pieces)

    def _deliver(self, fr: Frame, data: bytes, frames: list[Frame]) -> None:
        """Track a CRC-valid frame's seq; append it to ``frames`` unless it is a duplicate or
        out of order."""
        msg = fr.msg
        uptime = msg.uptime_us if type(msg) is Status else None
        # A STATUS whose uptime went back says the board restarted (PROTOCOL.md §3).
        ev = self.seq.update(fr.seq, data, restarted=uptime is not None
                             and self._uptime is not None and uptime < self._uptime)
        if ev:
            if ev >= SeqEvent.DUPLICATE:
                log.debug("dropped %s frame seq %d (%s)", type(msg).__name__, fr.seq, ev.name)
                return
            if ev >= SeqEvent.RESET:
                self._uptime = None     # a new count: the old uptime says nothing about it
            fr = Frame(fr.seq, msg, ev)
        if uptime is not None:
            self._uptime = uptime
        self._foreign_run = 0
        frames.append(fr)

    def _foreign(self, seg: bytes, res: ProtocolVersionError) -> bool:
        """Count a CRC-valid frame of another version; whether the mismatch is now a fact."""
        self.stats.version_mismatches += 1
        cls = MESSAGE_CLASSES.get(res.msg_type)
        if cls is None:
            log.debug("noise: %s", res)
            return False
        try:
            msg = cls.decode(cobs.decode(seg)[6:-2])
        except MalformedError:
            log.debug("noise: %s", res)
            return False
        if type(msg) is Info and msg.protocol_version == res.got:
            return True
        if res.got != self._foreign_ver:
            self._foreign_ver, self._foreign_run = res.got, 0
        self._foreign_run += 1
        log.debug("%s (%d in a row)", res, self._foreign_run)
        return self._foreign_run >= VERSION_RUN

    def _short(self, seg: bytes) -> None:
        """Count a segment too short to be or hold a frame (no salvage: it cannot hold one)."""
        st = self.stats
        try:
            cobs.decode(seg)
        except cobs.DecodeError:
            st.cobs_errors += 1
        else:
            st.truncated += 1
        st.garbage_bytes += len(seg)

    def _sync_stats(self) -> None:
        st, t = self.stats, self.seq
        st.seq_gaps, st.lost_frames, st.seq_resets = t.gaps, t.lost, t.resets
        st.seq_resyncs, st.duplicates, st.out_of_order = t.resyncs, t.duplicates, t.out_of_order

    def _trim(self, pieces: list[tuple[bytes, list[Frame]]] | None) -> None:
        """Keep only the newest MAX_ENCODED pending bytes: a frame may still start inside them."""
        cut = len(self._pending) - MAX_ENCODED
        st = self.stats
        if not self._run_over:
            st.oversize += 1
            self._run_over = True
        st.garbage_bytes += cut
        log.debug("%d bytes without a delimiter; dropped the oldest %d", len(self._pending), cut)
        if pieces is not None:
            pieces.append((self._pending[:cut], []))
        self._pending = self._pending[cut:]

    def _bad_segment(self, seg: bytes, res: FrameError, frames: list[Frame]) -> None:
        """Count a segment that did not decode; salvage embedded frames from damaged ones."""
        st = self.stats
        if isinstance(res, UnknownTypeError | MalformedError):
            # Intact frame (CRC good) that this side cannot use: not garbage, and its seq counts.
            if isinstance(res, UnknownTypeError):
                st.unknown_types += 1
            else:
                st.malformed += 1
            if res.seq is not None:
                self.seq.update(res.seq, seg)
            log.debug("dropped frame: %s", res)
            return
        if isinstance(res, CrcError):
            st.crc_errors += 1
        elif isinstance(res, CobsError):
            st.cobs_errors += 1
        elif isinstance(res, TruncatedError):
            st.truncated += 1
        cached = self._cache.get(seg)
        if cached is None:
            if len(self._cache) >= _SALVAGE_CACHE:
                self._cache.clear()
            cached = self._cache[seg] = salvage_bounded(seg)
        hits, complete = cached
        if not complete:
            st.salvage_limited += 1
        good = 0
        for s, e, frame in hits:
            good += e - s
            st.recovered += 1
            self._deliver(frame, seg[s:e], frames)
        st.garbage_bytes += len(seg) - good
        log.debug("damaged segment of %d bytes (%s), salvaged %d bytes", len(seg), res, good)
