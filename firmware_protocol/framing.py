"""Frame layer: header, CRC-16, COBS. A pure framer with no I/O (pymodbus style).

One frame on the wire::

    +-------------------------- COBS-encoded (no 0x00 inside) -----------------------+  +----+
    | ver u8 | type u8 | seq u32 LE | payload (0..389 B) | CRC-16 BE (2 B)           |  | 00 |
    +--------------------------------------------------------------------------------+  +----+
     raw offset 0      1           2                     6                  6+P         delimiter

* ``ver`` is :data:`PROTOCOL_VERSION`; ``type`` a :class:`MsgType`; ``seq`` counts every frame a
  sender emits (one counter per sender, all types), from 0 at boot, modulo 2**32.
* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR, i.e.
  ``binascii.crc_hqx(raw, 0xFFFF)``) over ver..payload, appended big-endian, so the CRC over the
  whole raw frame including its CRC is 0.
* The raw frame is COBS-encoded and followed by one 0x00. Extra 0x00 bytes (empty frames) are
  idle filler and are skipped silently.

Salvage: a damaged segment (bad COBS or CRC) may contain whole frames, e.g. when a delimiter was
lost or a noise burst ran into the next frame. The framer then searches the segment for embedded
COBS chains that decode to a CRC-valid frame of a known type, so a corruption event only costs
the frames it touched.
"""

from __future__ import annotations

import binascii
import re
import struct
from bisect import bisect_left, bisect_right
from dataclasses import dataclass, field

from cobs import cobs

from .clock import SeqEvent
from .commands import MESSAGE_CLASSES, Message
from .errors import (
    CobsError,
    CrcError,
    EncodeError,
    FrameError,
    MalformedError,
    OversizeError,
    ProtocolVersionError,
    TruncatedError,
    UnknownTypeError,
)
from .messages import MAX_LOG_BYTES, PROTOCOL_VERSION, MsgType

HEADER = struct.Struct("<BBI")
"""ver u8, type u8, seq u32 (little-endian): the first 6 raw bytes of every frame."""

CRC_INIT = 0xFFFF
"""CRC-16/CCITT-FALSE initial value."""

MAX_PAYLOAD = 5 + 6 * 64
"""Largest payload: a 64-channel SAMPLES (389 bytes)."""

MAX_RAW = HEADER.size + MAX_PAYLOAD + 2
"""Largest raw (un-COBSed) frame: 397 bytes."""

MAX_ENCODED = MAX_RAW + (MAX_RAW + 253) // 254
"""Largest COBS-encoded frame without its delimiter: 399 bytes."""

MAX_WIRE = MAX_ENCODED + 1
"""Largest frame on the wire including the 0x00 delimiter: 400 bytes."""

_MIN_RAW = HEADER.size + 2
_SEQ_MASK = 0xFFFFFFFF
_KNOWN_TYPES = bytes(sorted(MESSAGE_CLASSES))
_SAMPLES, _INFO, _LOG = int(MsgType.SAMPLES), int(MsgType.INFO), int(MsgType.LOG)
_FIXED_RAW_LEN = {int(t): HEADER.size + n + 2 for t, n in (
    (MsgType.STATUS, 31), (MsgType.ACK, 9), (MsgType.NACK, 10), (MsgType.SIM_TRUTH, 44),
    (MsgType.GET_INFO, 0), (MsgType.START, 12), (MsgType.STOP, 0), (MsgType.SET_GAIN, 2), (MsgType.PING, 4))}
_LOG_MIN_RAW = HEADER.size + 1 + 2
_LOG_MAX_RAW = HEADER.size + 1 + MAX_LOG_BYTES + 2
_LOG_MAX_WIRE = _LOG_MAX_RAW + 1  # a LOG is shorter than 254 raw bytes: one COBS overhead byte
_LOG_TARGETS = 8
SALVAGE_BYTES_PER_TRY = 8
"""Salvage examines at most one candidate per this many bytes of a damaged segment (plus 4)."""
"""Ends a LOG candidate is tried against per segment: the delimiter and a few hit starts."""
_CANDIDATE = re.compile(rb"(?=[\x03-\xff]" + re.escape(bytes([PROTOCOL_VERSION]))
                        + b"[" + b"".join(re.escape(bytes([t])) for t in _KNOWN_TYPES) + b"])", re.DOTALL)
"""Where a frame can begin: a code byte >= 3 (ver and type are non-zero), the version, a known type."""
_cobs_encode = cobs.encode
_cobs_decode = cobs.decode
_CobsDecodeError = cobs.DecodeError
_crc = binascii.crc_hqx


@dataclass(frozen=True, slots=True)
class Frame:
    """A decoded frame: the sender's sequence number and the message it carried.

    ``event`` is what the stream decoder's sequence tracking made of ``seq``
    (:class:`~firmware_protocol.clock.SeqEvent`: NEXT, or GAP / RESET / RESYNC right before this
    frame); it is not part of the frame's identity (equality and hash ignore it).
    """

    seq: int
    msg: Message
    event: SeqEvent = field(default=SeqEvent.NEXT, compare=False, repr=False)


def encode_raw(msg: Message, seq: int, *, version: int = PROTOCOL_VERSION) -> bytes:
    """Raw frame (header + payload + CRC), before COBS. Raises :class:`EncodeError`."""
    if not isinstance(seq, int) or not 0 <= seq <= _SEQ_MASK:
        raise EncodeError(f"seq={seq!r} must be an integer in [0, 2**32)")
    if type(msg) not in MESSAGE_CLASSES.values():
        raise EncodeError(f"{type(msg).__name__} is not a protocol message")
    if not 0 <= version <= 0xFF:
        raise EncodeError(f"version={version} must fit in a byte")
    raw = HEADER.pack(version, int(msg.TYPE), seq) + msg.encode()
    return raw + _crc(raw, CRC_INIT).to_bytes(2, "big")


def encode_frame(msg: Message, seq: int, *, version: int = PROTOCOL_VERSION) -> bytes:
    """Full wire bytes of one frame: COBS(raw frame) + b"\\x00".

    :param msg: any protocol message dataclass.
    :param seq: the sender's sequence number, 0..2**32-1 (wrap it with ``& 0xFFFFFFFF``).
    :param version: protocol version byte; only tests and fault injection change it.
    :raises EncodeError: a field of ``msg`` is out of range, or ``seq`` is not a u32.
    """
    return _cobs_encode(encode_raw(msg, seq, version=version)) + b"\x00"


def decode_segment(seg: bytes) -> Frame | FrameError:
    """Decode the bytes between two delimiters (no 0x00 inside) into a Frame or a typed reason.

    Checks, in order: COBS, length, CRC, version, type, payload. Never raises on bad input.
    """
    try:
        raw = _cobs_decode(seg)
    except _CobsDecodeError as exc:
        return CobsError(f"bad COBS in {len(seg)}-byte segment: {exc}")
    if len(raw) < _MIN_RAW:
        return TruncatedError(f"frame of {len(raw)} bytes is shorter than header + CRC ({_MIN_RAW})")
    if _crc(raw, CRC_INIT):
        return CrcError(f"CRC mismatch in {len(raw)}-byte frame")
    ver, typ, seq = HEADER.unpack_from(raw)
    if ver != PROTOCOL_VERSION:
        return ProtocolVersionError(ver, PROTOCOL_VERSION, typ, seq)
    cls = MESSAGE_CLASSES.get(typ)
    if cls is None:
        return UnknownTypeError(typ, seq)
    try:
        return Frame(seq, cls.decode(raw[6:-2]))
    except MalformedError as exc:
        exc.msg_type, exc.seq = typ, seq
        return exc


def _raw_byte(seg: bytes, s: int, k: int) -> int:
    """Raw (decoded) byte ``k`` of the COBS chain that starts at ``seg[s]``; -1 past its end."""
    n = len(seg)
    p = s
    while p < n:
        c = seg[p]
        if k < c - 1:
            q = p + 1 + k
            return seg[q] if q < n else -1
        if c < 0xFF:
            if k == c - 1:
                return 0 if p + c < n else -1  # the implied zero exists only if the chain goes on
            k -= c
        else:
            k -= c - 1
        p += c
    return -1


def _header_raw_len(seg: bytes, s: int, typ: int) -> int:
    """Raw length the frame starting at ``seg[s]`` must have: 0 if variable (LOG), -1 if none."""
    if typ == _SAMPLES:
        n_ch = _raw_byte(seg, s, 10)
        return HEADER.size + 5 + 6 * n_ch + 2 if 1 <= n_ch <= 64 else -1
    if typ == _INFO:
        n_gains = _raw_byte(seg, s, 23)
        return HEADER.size + 18 + 4 * n_gains + 2 if 1 <= n_gains <= 16 else -1
    if typ == _LOG:
        return 0
    return _FIXED_RAW_LEN[typ]


def _try(seg: bytes, s: int, e: int, want: int) -> Frame | None:
    """The frame ``seg[s:e]`` if its COBS chain lands exactly at ``e`` and it decodes to a
    CRC-valid frame of raw length ``want`` (0: any legal LOG length) with a valid payload."""
    try:
        raw = _cobs_decode(seg[s:e])
    except _CobsDecodeError:
        return None
    n = len(raw)
    if (n != want if want else not _LOG_MIN_RAW <= n <= _LOG_MAX_RAW) or _crc(raw, CRC_INIT):
        return None
    try:
        return Frame(int.from_bytes(raw[2:6], "little"), MESSAGE_CLASSES[raw[1]].decode(raw[6:-2]))
    except MalformedError:
        return None


def _chain_passes_over(seg: bytes, s: int, x: int) -> bool:
    """Whether the COBS chain from ``seg[s]`` (s < x) steps over ``x`` without landing on it."""
    p = s
    while p < x:
        p += seg[p]
    return p > x and p <= len(seg)


def salvage(seg: bytes) -> list[tuple[int, int, Frame]]:
    """Intact frames embedded in a damaged segment, as ``(begin, end, frame)`` in stream order
    (see :func:`salvage_bounded`, whose work bound it applies)."""
    return salvage_bounded(seg)[0]


def salvage_bounded(seg: bytes) -> tuple[list[tuple[int, int, Frame]], bool]:
    """Intact frames embedded in a damaged segment, and whether every candidate was examined.

    A candidate begins where a COBS code byte >= 3 is followed by the version byte and a known
    type byte (true of every valid frame). The header fixes the raw length L (SAMPLES and INFO
    by their count byte, the others by type), and a COBS chain of raw length L spans L + 1 or
    L + 2 bytes, so a candidate costs at most two C-level decodes. A LOG (variable length) is
    tried only against the ends where a frame must end: the segment's end (its delimiter) and
    the beginnings of other hits (a lost delimiter), at most ``_LOG_TARGETS`` of them. Only a
    CRC-valid frame of a known type, legal length and valid payload is accepted.

    Work bound: at most ``len(seg) // SALVAGE_BYTES_PER_TRY + 4`` candidates and LOG ends are
    examined, the ones nearest the delimiter first (that is where an untouched frame ends), so
    no input costs more than a few µs per byte. Real damage has a candidate or two per frame;
    only candidate-dense noise (``03 01 06`` repeated) reaches the bound, and the second value
    returned is then False.

    Selection: hits are taken from the right, largest end first, never overlapping; the frame
    that ends at the delimiter is what an untouched frame looks like, so it always wins. A hit
    that does not end at the delimiter is also dropped when it lies inside a LOG that starts
    earlier and whose COBS chain steps over the hit's first byte (a frame quoted in a damaged
    LOG's text; PROTOCOL.md §6).
    """
    n = len(seg)
    budget = n // SALVAGE_BYTES_PER_TRY + 4
    complete = True
    hits: list[tuple[int, int, Frame]] = []
    logs: list[int] = []
    seen: dict[bytes, Frame | None] = {}   # periodic input repeats the same candidate bytes
    fixed = _FIXED_RAW_LEN
    starts = [m.start() for m in _CANDIDATE.finditer(seg)]
    for s in reversed(starts):            # nearest the delimiter first
        if budget <= 0:
            complete = False
            break
        budget -= 1
        typ = seg[s + 2]
        want = fixed.get(typ)
        if want is None:
            if typ == _LOG:
                logs.append(s)
                continue
            want = _header_raw_len(seg, s, typ)
            if want < 0:
                continue
        e = s + want + 1
        if e > n or (s == 0 and e == n):   # (the whole segment already failed)
            continue
        # Follow the chain a few blocks: noise mostly overshoots at once, for free.
        p, k = s, 0
        while p < e and k < 8:
            p += seg[p]
            k += 1
        if p > e + 1 or (p == e + 1 and (p > n or (s == 0 and p == n))):
            continue
        if p == e + 1:
            e = p              # one 0xFF block on the way adds a byte
        key = seg[s:e]
        if key in seen:
            fr = seen[key]
        else:
            fr = seen[key] = _try(seg, s, e, want)
            if fr is None and p < e < n and 0xFF in key:
                fr = _try(seg, s, e + 1, want)
                if fr is not None:
                    e += 1
        if fr is not None:
            hits.append((s, e, fr))
    logs.reverse()
    if logs:
        targets = [n, *sorted({t for s0, _, _ in hits for t in (s0, s0 - 1)}, reverse=True)]
        tried: set[int] = set()
        for t in targets[:_LOG_TARGETS]:
            if t in tried:
                continue
            tried.add(t)
            for s in reversed(logs[bisect_left(logs, t - _LOG_MAX_WIRE):
                                   bisect_right(logs, t - _LOG_MIN_RAW - 1)]):
                if s == 0 and t == n:
                    continue
                if budget <= 0:
                    complete = False
                    break
                budget -= 1
                fr = _try(seg, s, t, 0)
                if fr is not None:
                    hits.append((s, t, fr))
                    if len(targets) < _LOG_TARGETS:
                        targets += (s, s - 1)
    if not hits:
        return hits, complete
    # Right to left: the largest end first; among equal ends the later start (the shorter).
    hits.sort(key=lambda h: (h[1], h[0]), reverse=True)
    chosen: list[tuple[int, int, Frame]] = []
    edge = n
    for h in hits:
        if h[1] <= edge:
            chosen.append(h)
            edge = h[0]
    chosen.reverse()
    if logs:
        chosen = [h for h in chosen if h[1] == n or not _nested_in_log(seg, h[0], logs, chosen)]
    return chosen, complete


def _nested_in_log(seg: bytes, x: int, logs: list[int], chosen: list[tuple[int, int, Frame]]) -> bool:
    """Whether a LOG candidate that starts before ``x`` (and outside every chosen frame) has a
    COBS chain that steps over ``x``: the hit at ``x`` is then text of that LOG."""
    for s in logs:
        if s >= x:
            break
        if x - s > _LOG_MAX_WIRE or any(b <= s < e for b, e, _ in chosen):
            continue
        if _chain_passes_over(seg, s, x):
            return True
    return False


def find_embedded(seg: bytes, start: int = 0, *, skip_whole: bool = False) -> tuple[int, int, Frame] | None:
    """First frame :func:`salvage` takes from ``seg[start:]``, as ``(begin, end, frame)``, or None.

    ``skip_whole`` leaves out the candidate spanning all of ``seg[start:]`` (the caller already
    tried it); without it, an intact ``seg[start:]`` is returned whole.
    """
    part = seg[start:]
    if not skip_whole:
        res = decode_segment(part)
        if type(res) is Frame:
            return start, len(seg), res
    hits = salvage(part)
    if not hits:
        return None
    s, e, fr = hits[0]
    return start + s, start + e, fr


def decode_frame(buf: bytes) -> tuple[int, Frame | FrameError | None]:
    """Pure framer: decode the first frame at the start of ``buf``; no I/O, no state.

    :returns: ``(used, result)``. Drop ``used`` bytes from the front of ``buf`` and call again.

        * ``result`` is a :class:`Frame`: a good frame.
        * ``result`` is a :class:`FrameError` subclass instance (returned, not raised): the
          ``used`` bytes were bad; the class says why (:class:`CrcError`, :class:`CobsError`,
          :class:`TruncatedError`, :class:`OversizeError`, :class:`UnknownTypeError`,
          :class:`MalformedError`, :class:`ProtocolVersionError`).
        * ``result`` is None and ``used == 0``: no complete frame yet, append more bytes.
        * ``result`` is None and ``used > 0``: idle delimiters were skipped.

    A damaged segment that contains an intact frame is split: the damaged prefix is returned as
    an error first, then the embedded frame on the next call.
    """
    end = buf.find(0)
    if end < 0:
        if len(buf) > MAX_ENCODED:
            cut = len(buf) - MAX_ENCODED
            return cut, OversizeError(f"{len(buf)} bytes without a delimiter; dropped {cut}")
        return 0, None
    if end == 0:
        n = 1
        while n < len(buf) and buf[n] == 0:
            n += 1
        return n, None
    seg = bytes(buf[:end])
    res = decode_segment(seg)
    if type(res) is Frame:
        return end + 1, res
    if isinstance(res, CobsError | CrcError | TruncatedError):
        hit = find_embedded(seg, skip_whole=True)
        if hit is not None:
            s, e, frame = hit
            if s > 0:
                head = decode_segment(seg[:s])
                return s, head if isinstance(head, FrameError) else CrcError("damaged bytes")
            return e, frame
    return end + 1, res
