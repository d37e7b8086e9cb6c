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
import struct
from dataclasses import dataclass

from cobs import cobs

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
from .messages import PROTOCOL_VERSION, MsgType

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
_cobs_encode = cobs.encode
_cobs_decode = cobs.decode
_CobsDecodeError = cobs.DecodeError
_crc = binascii.crc_hqx


@dataclass(frozen=True, slots=True)
class Frame:
    """A decoded frame: the sender's sequence number and the message it carried."""

    seq: int
    msg: Message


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


def _expected_raw_len(raw: bytes) -> int:
    """Raw length a frame starting like ``raw`` must have: -1 if variable (LOG), 0 if impossible."""
    typ = raw[1]
    if typ == _SAMPLES:
        return HEADER.size + 5 + 6 * raw[10] + 2 if len(raw) > 10 else 0
    if typ == _INFO:
        return HEADER.size + 18 + 4 * raw[23] + 2 if len(raw) > 23 else 0
    if typ == _LOG:
        return -1
    return _FIXED_RAW_LEN.get(typ, 0)


def find_embedded(seg: bytes, start: int = 0, *, skip_whole: bool = False) -> tuple[int, int, Frame] | None:
    """First complete frame embedded in ``seg[start:]``, as ``(begin, end, frame)``, or None.

    A candidate begins where a COBS code byte >= 3 is followed by the version byte and a known
    type byte (true of every valid frame). Its possible ends are the points its COBS chain lands
    on; the header fixes the frame length (except for LOG), so usually one end is CRC-checked.
    Work per candidate is bounded by a walk of at most MAX_ENCODED bytes: random noise is
    scanned at tens of MB/s; the worst periodic patterns (``03 01 06`` repeated) at about
    10 kB/s, hence salvage runs only on damaged segments. Only a
    CRC-valid frame of a known type and valid payload is accepted, so random data passes with
    probability about 2**-16 per checked end. ``skip_whole`` skips the candidate
    ``(0, len(seg))`` that the caller already tried.
    """
    n = len(seg)
    find = seg.find
    ver = PROTOCOL_VERSION
    i = find(ver, start + 1)
    while 0 < i < n - 1:
        s = i - 1
        if seg[s] >= 3 and seg[i + 1] in _KNOWN_TYPES:
            # Walk the COBS chain; record each landing point and the decoded length up to it.
            landings: list[tuple[int, int]] = []
            limit = min(n, s + MAX_ENCODED)
            e, length = s, 0
            while True:
                c = seg[e]
                if e + c > limit:
                    break
                length += c - 1
                e += c
                landings.append((e, length))
                if e >= limit:
                    break
                if c < 0xFF:
                    length += 1  # the implied zero, present only if the chain continues
            if landings:
                raw = _cobs_decode(seg[s:landings[-1][0]])  # well-formed COBS by construction
                want = _expected_raw_len(raw)
                for e, length in landings:
                    if length < _MIN_RAW or (want >= 0 and length != want):
                        continue
                    if (skip_whole and s == 0 and e == n) or _crc(raw[:length], CRC_INIT):
                        continue
                    res = decode_segment(seg[s:e])
                    if type(res) is Frame:
                        return s, e, res
        i = find(ver, i + 1)
    return None


def salvage(seg: bytes) -> list[tuple[int, int, Frame]]:
    """All frames embedded in a damaged segment, greedy left to right, non-overlapping."""
    hits: list[tuple[int, int, Frame]] = []
    pos = 0
    while True:
        hit = find_embedded(seg, pos, skip_whole=True)
        if hit is None:
            return hits
        hits.append(hit)
        pos = hit[1]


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
