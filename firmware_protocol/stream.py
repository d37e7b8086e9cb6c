"""Streaming decoder, sequence-gap tracking and board-timestamp unwrapping (no I/O).

:class:`StreamDecoder` takes byte chunks of any size and returns the frames completed so far.
Bad bytes never raise: they are counted in :class:`DecoderStats` and logged at DEBUG level. The
one exception is a CRC-valid frame of another protocol version, which raises
:class:`ProtocolVersionError` (see :meth:`StreamDecoder.feed` for the state it leaves behind).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

from .errors import (
    CobsError,
    CrcError,
    FrameError,
    MalformedError,
    ProtocolVersionError,
    TruncatedError,
    UnknownTypeError,
)
from .framing import MAX_ENCODED, Frame, decode_segment, salvage

log = logging.getLogger(__name__)

_U32 = 1 << 32
_HALF = 1 << 31


def wrap_delta(a: int, b: int) -> int:
    """The signed difference ``a - b`` of two u32 board counters (µs or seq), taking the
    shorter way round: in ``[-2**31, 2**31)``. Unwrapped ``a`` near an unwrapped ``B`` whose
    raw value is ``b`` (or ``B`` itself: it is the same mod 2**32) is ``B + wrap_delta(a, b)``.
    """
    d = (a - b) % _U32
    return d - _U32 if d >= _HALF else d


class SeqTracker:
    """Wrap-safe gap detector for a 32-bit sequence number that increments by 1 per frame.

    A forward step of ``d`` (modulo 2**32, ``d < 2**31``) means ``d - 1`` frames were lost. A
    repeat is a duplicate. A backward step (``d >= 2**31``) is taken as the sender restarting
    (board reset) and counted in :attr:`resets`, not as loss.
    """

    __slots__ = ("duplicates", "last", "resets")

    def __init__(self) -> None:
        self.last: int | None = None
        self.resets = 0
        self.duplicates = 0

    def update(self, seq: int) -> int:
        """Record ``seq``; return how many sequence numbers were skipped before it (0 if none)."""
        last = self.last
        self.last = seq
        if last is None:
            return 0
        d = (seq - last) & 0xFFFFFFFF
        if d == 1:
            return 0
        if d == 0:
            self.duplicates += 1
            return 0
        if d >= _HALF:
            self.resets += 1
            return 0
        return d - 1

    def reset(self) -> None:
        """Forget the last sequence number (after a reconnect or a board reset)."""
        self.last = None


class TimestampUnwrapper:
    """Unwraps the board's u32 µs clock (wraps every 71.6 min) into a monotonic int of µs.

    Correct as long as consecutive calls are less than 2**31 µs (35.8 min) apart; a small
    backward step (out-of-order input) is returned as a smaller value, not as a wrap.
    The first value returned equals the first raw value.
    """

    __slots__ = ("_last", "_total")

    def __init__(self) -> None:
        self._last: int | None = None
        self._total = 0

    def unwrap(self, t_us: int) -> int:
        """Board time ``t_us`` (u32, µs) -> unwrapped time in µs since the board's epoch."""
        last = self._last
        self._last = t_us
        if last is None:
            self._total = t_us
            return t_us
        self._total += wrap_delta(t_us, last)
        return self._total

    def reset(self) -> None:
        """Start over (after a board reset)."""
        self._last = None
        self._total = 0


@dataclass(slots=True)
class DecoderStats:
    """Running counters of a :class:`StreamDecoder`. Event counters count damaged segments.

    :ivar frames: good frames returned (including salvaged ones).
    :ivar bytes: bytes fed.
    :ivar crc_errors: segments that were valid COBS but failed the CRC.
    :ivar cobs_errors: segments that were not valid COBS.
    :ivar truncated: COBS-valid segments shorter than header + CRC.
    :ivar oversize: times more than MAX_ENCODED bytes arrived without a delimiter.
    :ivar garbage_bytes: bytes discarded as not part of any good or CRC-valid frame.
    :ivar recovered: good frames salvaged from inside damaged segments.
    :ivar seq_gaps: gap events (a forward jump of the sequence number by more than 1).
    :ivar lost_frames: total sequence numbers skipped (wrap-safe).
    :ivar seq_resets: backward jumps of the sequence number (sender restarted).
    :ivar duplicates: frames repeating the previous sequence number.
    :ivar unknown_types: CRC-valid frames of an unknown message type (dropped).
    :ivar malformed: CRC-valid frames whose payload is invalid for their type (dropped).
    :ivar version_mismatches: CRC-valid frames of another protocol version.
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
    duplicates: int = 0
    unknown_types: int = 0
    malformed: int = 0
    version_mismatches: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for diagnostics and logging)."""
        return asdict(self)


class StreamDecoder:
    """Incremental decoder: ``feed(chunk) -> list[Frame]`` for chunks of any size.

    Resynchronises on the next 0x00 after garbage; salvages intact frames from damaged segments
    (lost delimiter, noise burst merged with a frame), so each corruption costs only the frames
    it touched. Holds at most :data:`MAX_ENCODED` pending bytes.

    :param raise_on_version_mismatch: raise :class:`ProtocolVersionError` on a CRC-valid frame of
        another version (default). If False, such frames are only counted and dropped.
    """

    def __init__(self, *, raise_on_version_mismatch: bool = True) -> None:
        self.stats = DecoderStats()
        self.seq = SeqTracker()
        self.raise_on_version_mismatch = raise_on_version_mismatch
        self._pending = b""
        self._backlog = False

    @property
    def pending_bytes(self) -> int:
        """Bytes buffered while waiting for a delimiter."""
        return len(self._pending)

    def reset_sequence(self) -> None:
        """Forget the last sequence number, so the next frame starts a fresh count (no gap).

        Call it after (re)opening the port or when a board reset is known, so the jump is not
        counted as loss. (The board's counter runs on across START/STOP; no reset is needed there.)
        """
        self.seq.reset()

    def reset(self) -> None:
        """Drop buffered bytes and the sequence state (after reopening the port); keeps stats."""
        self._pending = b""
        self._backlog = False
        self.seq.reset()

    def feed(self, chunk: bytes) -> list[Frame]:
        """Consume ``chunk`` and return the good frames it completed, in order.

        :raises ProtocolVersionError: a CRC-valid frame carries another protocol version (and
            ``raise_on_version_mismatch``). The decoder stays consistent: the offending frame is
            consumed and counted; frames decoded earlier in this call are in the exception's
            ``frames`` attribute; the bytes after the offending frame stay buffered, so
            ``feed(b"")`` (or the next chunk) carries on exactly where it stopped.
        """
        st = self.stats
        st.bytes += len(chunk)
        chunk = bytes(chunk)
        if 0 not in chunk and not self._backlog:  # mid-frame: just buffer, no re-splitting
            self._pending += chunk
            if len(self._pending) > MAX_ENCODED:
                self._trim()
            return []
        data = self._pending + chunk if self._pending else chunk
        self._backlog = False
        parts = data.split(b"\x00")
        self._pending = parts.pop()
        if len(self._pending) > MAX_ENCODED:
            self._trim()
        out: list[Frame] = []
        update = self.seq.update
        for i, seg in enumerate(parts):
            if not seg:
                continue
            res = decode_segment(seg)
            if type(res) is Frame:
                gap = update(res.seq)
                if gap:
                    st.seq_gaps += 1
                    st.lost_frames += gap
                out.append(res)
                continue
            if type(res) is ProtocolVersionError:
                st.version_mismatches += 1
                self._track(res.seq)
                log.debug("%s", res)
                if self.raise_on_version_mismatch:
                    rest = parts[i + 1:]
                    if rest:
                        self._pending = b"\x00".join(rest) + b"\x00" + self._pending
                        self._backlog = True  # complete frames wait in _pending
                    st.frames += len(out)
                    st.seq_resets, st.duplicates = self.seq.resets, self.seq.duplicates
                    res.frames = out
                    raise res
                continue
            self._bad_segment(seg, res, out)
        st.frames += len(out)
        st.seq_resets, st.duplicates = self.seq.resets, self.seq.duplicates
        return out

    def _trim(self) -> None:
        """Keep only the newest MAX_ENCODED pending bytes: a frame may still start inside them."""
        cut = len(self._pending) - MAX_ENCODED
        self.stats.oversize += 1
        self.stats.garbage_bytes += cut
        log.debug("%d bytes without a delimiter; dropped the oldest %d", len(self._pending), cut)
        self._pending = self._pending[cut:]

    def _track(self, seq: int) -> None:
        gap = self.seq.update(seq)
        if gap:
            self.stats.seq_gaps += 1
            self.stats.lost_frames += gap

    def _bad_segment(self, seg: bytes, res: FrameError, out: list[Frame]) -> None:
        """Count a segment that did not decode; salvage embedded frames from damaged ones."""
        st = self.stats
        if isinstance(res, UnknownTypeError | MalformedError):
            # Intact frame (CRC good) that this side cannot use: not garbage, and its seq counts.
            if isinstance(res, UnknownTypeError):
                st.unknown_types += 1
            else:
                st.malformed += 1
            if res.seq is not None:
                self._track(res.seq)
            log.debug("dropped frame: %s", res)
            return
        if isinstance(res, CrcError):
            st.crc_errors += 1
        elif isinstance(res, CobsError):
            st.cobs_errors += 1
        elif isinstance(res, TruncatedError):
            st.truncated += 1
        good = 0
        for s, e, frame in salvage(seg):
            good += e - s
            st.recovered += 1
            self._track(frame.seq)
            out.append(frame)
        st.garbage_bytes += len(seg) - good
        log.debug("damaged segment of %d bytes (%s), salvaged %d bytes", len(seg), res, good)
