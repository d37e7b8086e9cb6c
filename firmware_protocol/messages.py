"""Message payloads of the PSN board-host protocol (see ``PROTOCOL.md``, the single source).

Each message is a frozen dataclass. ``msg.encode() -> bytes`` gives the *payload* (what follows
the 6-byte frame header) and ``Cls.decode(payload) -> Cls`` parses it. Framing (header, CRC,
COBS) lives in :mod:`firmware_protocol.framing`.

All multi-byte integers and floats are little-endian; ``f32`` is IEEE-754 binary32 and ``f64``
binary64. Float fields are rounded to the wire width on encode. Times on the wire are board
ticks in µs (suffix ``_us``); convert with :data:`US_TO_S`.

``encode()`` validates and raises :class:`EncodeError` (a ``ValueError``) with a message naming
the field. ``decode()`` raises :class:`MalformedError` on a payload of the wrong length or with an
illegal value; the framer turns that into a counted, returned reason.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from itertools import pairwise
from typing import ClassVar, Self

from .errors import EncodeError, MalformedError

PROTOCOL_VERSION = 1
"""Version byte of every frame this package writes and accepts."""

US_TO_S = 1e-6
"""Seconds per board tick (board timestamps are in µs)."""

MAX_CHANNELS = 64
"""Channel indices are 0..63; a channel mask is a u64."""

MAX_GAINS = 16
"""The gain index travels in a 4-bit field, so a gain table has 1..16 entries."""

MAX_LOG_BYTES = 240
"""Longest LOG text in UTF-8 bytes."""

ALL_CHANNELS = 0xFF
"""``SetGain.channel`` value that addresses every channel."""

GAIN_AUTO_WIRE = 0xFF
"""Wire value of ``SetGain.gain_idx`` for automatic gain (``gain_idx=None`` in Python)."""


class MsgType(IntEnum):
    """Message type byte. Board to host is 0x01..0x7F, host to board 0x81..0xFF."""

    INFO = 0x01
    SAMPLES = 0x02
    STATUS = 0x03
    ACK = 0x04
    NACK = 0x05
    LOG = 0x06
    SIM_TRUTH = 0x7F  # sent only by the simulated board
    GET_INFO = 0x81
    START = 0x82
    STOP = 0x83
    SET_GAIN = 0x84
    PING = 0x85


class ChannelFlag(IntFlag):
    """Per-channel condition of one sample (``Samples.flags[i]``)."""

    NONE = 0
    SATURATED = 0x1  # the ADC count is at full scale at the reported gain
    AMBIENT_OVERLOAD = 0x2  # ambient light drove the photodiode front end out of its linear range


class ErrorCode(IntEnum):
    """Reason code carried by :class:`Nack` (``OK`` is implied by :class:`Ack`)."""

    OK = 0
    UNKNOWN_COMMAND = 1  # type byte unknown to the board, or a board-to-host type
    BAD_LENGTH = 2  # payload length wrong for the command type
    BAD_ARGUMENT = 3  # a field out of range (rate, mask, channel, gain index)
    BAD_STATE = 4  # e.g. START while streaming
    VERSION_MISMATCH = 5  # header version differs; detail = the board's version


class BoardState(IntEnum):
    """Acquisition state reported in :class:`Status`."""

    IDLE = 0
    STREAMING = 1


class LogLevel(IntEnum):
    """LOG severity; the values are those of Python's :mod:`logging`."""

    DEBUG = 10
    INFO = 20
    WARNING = 30
    ERROR = 40


def _check_uint(name: str, value: int, bits: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < (1 << bits):
        raise EncodeError(f"{name}={value!r} must be an integer in [0, 2**{bits})")


def _check_len(payload: bytes, n: int, msg_type: MsgType) -> None:
    if len(payload) != n:
        raise MalformedError(f"{msg_type.name} payload must be {n} bytes, got {len(payload)}", int(msg_type))


# ---------------------------------------------------------------------------------------------
# Board to host
# ---------------------------------------------------------------------------------------------

_INFO_HEAD = struct.Struct("<BBBBIBBHfBB")  # 18 bytes, then n_gains x f32
_INFO_SIMULATED = 0x01


@dataclass(frozen=True, slots=True)
class Info:
    """INFO (0x01): what the board is. Sent in reply to GET_INFO (before its ACK).

    Payload (18 + 4·G bytes)::

        off  size  field
        0    u8    protocol_version   the board's PROTOCOL_VERSION
        1    u8    fw_major
        2    u8    fw_minor
        3    u8    fw_patch
        4    u32   board_id           serial number
        8    u8    n_channels         1..64
        9    u8    adc_bits           1..16
        10   u16   max_rate_hz        highest START rate, Hz
        12   f32   full_scale_mv      ADC full scale, mV
        16   u8    flags              bit 0: simulated board
        17   u8    G = n_gains        1..16
        18   G×f32 gains              amplifier gain of each gain index (dimensionless)

    Host conversion: ``signal_mV = count * full_scale_mv / 2**adc_bits / gains[gain_idx]``
    (:meth:`count_to_mv`).
    """

    TYPE: ClassVar[MsgType] = MsgType.INFO
    protocol_version: int
    firmware_version: tuple[int, int, int]
    board_id: int
    n_channels: int
    adc_bits: int
    max_rate_hz: int
    full_scale_mv: float
    gains: tuple[float, ...]
    simulated: bool = False

    def count_to_mv(self, count: int, gain_idx: int) -> float:
        """Signal in mV referred to unity gain, from a raw ADC count and its gain index."""
        return count * self.full_scale_mv / (1 << self.adc_bits) / self.gains[gain_idx]

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on an out-of-range field."""
        _check_uint("protocol_version", self.protocol_version, 8)
        if len(self.firmware_version) != 3:
            raise EncodeError(f"firmware_version={self.firmware_version!r} must be (major, minor, patch)")
        for part in self.firmware_version:
            _check_uint("firmware_version part", part, 8)
        _check_uint("board_id", self.board_id, 32)
        if not 1 <= self.n_channels <= MAX_CHANNELS:
            raise EncodeError(f"n_channels={self.n_channels} must be in 1..{MAX_CHANNELS}")
        if not 1 <= self.adc_bits <= 16:
            raise EncodeError(f"adc_bits={self.adc_bits} must be in 1..16 (counts are u16)")
        _check_uint("max_rate_hz", self.max_rate_hz, 16)
        if not 1 <= len(self.gains) <= MAX_GAINS:
            raise EncodeError(f"gains has {len(self.gains)} entries, must have 1..{MAX_GAINS}")
        if not (all(0 < g < math.inf for g in self.gains) and 0 < self.full_scale_mv < math.inf):
            raise EncodeError("gains and full_scale_mv must be positive and finite")
        fw = self.firmware_version
        head = _INFO_HEAD.pack(self.protocol_version, fw[0], fw[1], fw[2], self.board_id,
                               self.n_channels, self.adc_bits, self.max_rate_hz, self.full_scale_mv,
                               _INFO_SIMULATED if self.simulated else 0, len(self.gains))
        return head + struct.pack(f"<{len(self.gains)}f", *self.gains)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse an INFO payload; raises :class:`MalformedError`."""
        if len(payload) < _INFO_HEAD.size:
            raise MalformedError(f"INFO payload too short ({len(payload)} bytes)", int(cls.TYPE))
        pv, fw0, fw1, fw2, bid, nch, bits, rate, fs, flags, ng = _INFO_HEAD.unpack_from(payload)
        if len(payload) != _INFO_HEAD.size + 4 * ng or not 1 <= ng <= MAX_GAINS:
            raise MalformedError(f"INFO with {ng} gains must be {_INFO_HEAD.size + 4 * ng} bytes, "
                                 f"got {len(payload)}", int(cls.TYPE))
        gains = struct.unpack_from(f"<{ng}f", payload, _INFO_HEAD.size)
        if not (1 <= nch <= MAX_CHANNELS and 1 <= bits <= 16 and 0 < fs < math.inf
                and all(0 < g < math.inf for g in gains)):
            raise MalformedError(f"INFO out of range: n_channels={nch}, adc_bits={bits}, "
                                 f"full_scale_mv={fs}, gains={list(gains)}", int(cls.TYPE))
        return cls(pv, (fw0, fw1, fw2), bid, nch, bits, rate, fs, gains, bool(flags & _INFO_SIMULATED))


# Low nibble of a gain/flags byte is the gain index, bits 4-5 the ChannelFlag bits (6-7 reserved).
_LO_NIBBLE = bytes(b & 0x0F for b in range(256))
_HI_NIBBLE = bytes((b >> 4) & 0x03 for b in range(256))
# Channel lists already checked (strictly ascending, < 64), so the per-frame check is one lookup.
_CHANNELS_OK: dict[bytes, tuple[int, ...]] = {}
_CHANNELS_OK_MAX = 1024


def _checked_channels(raw: bytes) -> tuple[int, ...] | None:
    ch = _CHANNELS_OK.get(raw)
    if ch is None:
        if raw[-1] >= MAX_CHANNELS or any(a >= b for a, b in pairwise(raw)):
            return None
        ch = tuple(raw)
        if len(_CHANNELS_OK) < _CHANNELS_OK_MAX:
            _CHANNELS_OK[raw] = ch
    return ch
_SAMPLES_T = struct.Struct("<IB")
_U16_ARRAYS: dict[int, struct.Struct] = {n: struct.Struct(f"<{2 * n}H") for n in range(MAX_CHANNELS + 1)}


@dataclass(frozen=True, slots=True)
class Samples:
    """SAMPLES (0x02): one multiplexed sweep over the enabled channels.

    Payload (5 + 6·N bytes, N = 1..64 channels, arrays in ascending channel order)::

        off       size   field
        0         u32    t_us            board time of the sweep start, µs (wraps every 71.6 min)
        4         u8     N
        5         N×u8   channels        channel index 0..63, strictly ascending
        5+N       N×u16  offsets_us      when channel i was sampled, µs after t_us
        5+3N      N×u16  counts          raw ADC count
        5+5N      N×u8   gain_flags      bits 0-3 gain index, bit 4 SATURATED,
                                         bit 5 AMBIENT_OVERLOAD, bits 6-7 zero (ignored on receive)

    A payload whose channels are not strictly ascending in 0..63 is malformed.

    ``gain_idx[i]`` and ``flags[i]`` are plain ints; ``ChannelFlag(flags[i])`` names the bits.
    """

    TYPE: ClassVar[MsgType] = MsgType.SAMPLES
    t_us: int
    channels: tuple[int, ...]
    offsets_us: tuple[int, ...]
    counts: tuple[int, ...]
    gain_idx: tuple[int, ...]
    flags: tuple[int, ...]

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on mismatched lengths or a field out of range."""
        n = len(self.channels)
        if not 1 <= n <= MAX_CHANNELS:
            raise EncodeError(f"SAMPLES needs 1..{MAX_CHANNELS} channels, got {n}")
        for name in ("offsets_us", "counts", "gain_idx", "flags"):
            if len(getattr(self, name)) != n:
                raise EncodeError(f"{name} has {len(getattr(self, name))} entries, channels has {n}")
        _check_uint("t_us", self.t_us, 32)
        if any(not 0 <= c < MAX_CHANNELS for c in self.channels) or any(
                a >= b for a, b in pairwise(self.channels)):
            raise EncodeError(f"channels={self.channels} must be strictly ascending in 0..63")
        for name, bits in (("offsets_us", 16), ("counts", 16), ("gain_idx", 4), ("flags", 2)):
            for v in getattr(self, name):
                _check_uint(name, int(v), bits)
        gf = bytes((g | (f << 4)) for g, f in zip(self.gain_idx, self.flags, strict=True))
        return (_SAMPLES_T.pack(self.t_us, n) + bytes(self.channels)
                + _U16_ARRAYS[n].pack(*self.offsets_us, *self.counts) + gf)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse a SAMPLES payload; raises :class:`MalformedError`."""
        if len(payload) < 5:
            raise MalformedError(f"SAMPLES payload too short ({len(payload)} bytes)", int(cls.TYPE))
        n = payload[4]
        if len(payload) != 5 + 6 * n or not 1 <= n <= MAX_CHANNELS:
            raise MalformedError(f"SAMPLES with N={n} must be {5 + 6 * n} bytes (N in 1..64), "
                                 f"got {len(payload)}", int(cls.TYPE))
        channels = _checked_channels(payload[5:5 + n])
        if channels is None:
            raise MalformedError(f"SAMPLES channels {list(payload[5:5 + n])} are not strictly ascending "
                                 f"in 0..63", int(cls.TYPE))
        u16 = _U16_ARRAYS[n].unpack_from(payload, 5 + n)
        gf = payload[5 + 5 * n:]
        return cls(_SAMPLES_T.unpack_from(payload)[0], channels, u16[:n], u16[n:],
                   tuple(gf.translate(_LO_NIBBLE)), tuple(gf.translate(_HI_NIBBLE)))


_STATUS = struct.Struct("<QIIIBHQ")


@dataclass(frozen=True, slots=True)
class Status:
    """STATUS (0x03): board health, sent at 1 Hz and whenever ``state`` changes.

    Payload (31 bytes)::

        off  size  field
        0    u64   uptime_us      µs since boot
        8    u32   overruns       sweeps skipped because the previous one was not finished
        12   u32   dropped_tx     frames discarded because the transmit buffer was full
        16   u32   rx_errors      received command frames dropped as unreadable (COBS, CRC, length)
        20   u8    state          BoardState: 0 idle, 1 streaming
        21   u16   rate_hz        current sweep rate, Hz (0 when idle)
        23   u64   channel_mask   enabled channels, bit i = channel i
    """

    TYPE: ClassVar[MsgType] = MsgType.STATUS
    uptime_us: int
    overruns: int
    dropped_tx: int
    rx_errors: int
    state: BoardState
    rate_hz: int
    channel_mask: int

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on a field out of range."""
        for name, bits in (("uptime_us", 64), ("overruns", 32), ("dropped_tx", 32), ("rx_errors", 32),
                           ("state", 8), ("rate_hz", 16), ("channel_mask", 64)):
            _check_uint(name, int(getattr(self, name)), bits)
        return _STATUS.pack(self.uptime_us, self.overruns, self.dropped_tx, self.rx_errors,
                            int(self.state), self.rate_hz, self.channel_mask)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse a STATUS payload; raises :class:`MalformedError`."""
        _check_len(payload, _STATUS.size, cls.TYPE)
        up, ovr, drop, rxe, state, rate, mask = _STATUS.unpack(payload)
        try:
            st = BoardState(state)
        except ValueError:
            raise MalformedError(f"STATUS state {state} unknown", int(cls.TYPE)) from None
        return cls(up, ovr, drop, rxe, st, rate, mask)


_ACK = struct.Struct("<BII")
_NACK = struct.Struct("<BIBI")


@dataclass(frozen=True, slots=True)
class Ack:
    """ACK (0x04): the command identified by (``cmd_type``, ``cmd_seq``) was accepted.

    Payload (9 bytes)::

        off  size  field
        0    u8    cmd_type   the command's MsgType
        1    u32   cmd_seq    the command frame's sequence number
        5    u32   detail     PING: the echoed token; otherwise 0
    """

    TYPE: ClassVar[MsgType] = MsgType.ACK
    cmd_type: int
    cmd_seq: int
    detail: int = 0

    @property
    def code(self) -> ErrorCode:
        """Always :attr:`ErrorCode.OK`, so ACK and NACK can be handled alike."""
        return ErrorCode.OK

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on a field out of range."""
        _check_uint("cmd_type", int(self.cmd_type), 8)
        _check_uint("cmd_seq", self.cmd_seq, 32)
        _check_uint("detail", self.detail, 32)
        return _ACK.pack(int(self.cmd_type), self.cmd_seq, self.detail)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse an ACK payload; raises :class:`MalformedError`."""
        _check_len(payload, _ACK.size, cls.TYPE)
        return cls(*_ACK.unpack(payload))


@dataclass(frozen=True, slots=True)
class Nack:
    """NACK (0x05): the command identified by (``cmd_type``, ``cmd_seq``) was refused.

    Payload (10 bytes)::

        off  size  field
        0    u8    cmd_type   the command's type byte as received
        1    u32   cmd_seq    the command frame's sequence number
        5    u8    code       ErrorCode, never OK
        6    u32   detail     VERSION_MISMATCH: the board's protocol version;
                              BAD_ARGUMENT: payload offset of the bad field; otherwise 0
    """

    TYPE: ClassVar[MsgType] = MsgType.NACK
    cmd_type: int
    cmd_seq: int
    code: ErrorCode
    detail: int = 0

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on a field out of range or ``code=OK``."""
        _check_uint("cmd_type", int(self.cmd_type), 8)
        _check_uint("cmd_seq", self.cmd_seq, 32)
        _check_uint("detail", self.detail, 32)
        try:
            code = ErrorCode(int(self.code))
        except ValueError:
            code = ErrorCode.OK
        if code == ErrorCode.OK:
            raise EncodeError(f"NACK code={self.code!r} must be an ErrorCode other than OK")
        return _NACK.pack(int(self.cmd_type), self.cmd_seq, int(code), self.detail)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse a NACK payload; raises :class:`MalformedError`."""
        _check_len(payload, _NACK.size, cls.TYPE)
        typ, seq, code, detail = _NACK.unpack(payload)
        try:
            ec = ErrorCode(code)
        except ValueError:
            raise MalformedError(f"NACK error code {code} unknown", int(cls.TYPE)) from None
        if ec == ErrorCode.OK:
            raise MalformedError("NACK with code OK", int(cls.TYPE))
        return cls(typ, seq, ec, detail)


@dataclass(frozen=True, slots=True)
class Log:
    """LOG (0x06): a line of firmware log text.

    Payload (1 + L bytes, L = 0..240)::

        off  size  field
        0    u8    level   LogLevel (10 debug, 20 info, 30 warning, 40 error; others allowed)
        1    L     text    UTF-8, no terminator; invalid sequences decode as U+FFFD
    """

    TYPE: ClassVar[MsgType] = MsgType.LOG
    level: int
    text: str

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` if the text exceeds 240 UTF-8 bytes."""
        _check_uint("level", int(self.level), 8)
        raw = self.text.encode("utf-8")
        if len(raw) > MAX_LOG_BYTES:
            raise EncodeError(f"LOG text is {len(raw)} UTF-8 bytes, at most {MAX_LOG_BYTES} fit")
        return bytes((int(self.level),)) + raw

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse a LOG payload; raises :class:`MalformedError` when empty or too long."""
        if not 1 <= len(payload) <= 1 + MAX_LOG_BYTES:
            raise MalformedError(f"LOG payload must be 1..{1 + MAX_LOG_BYTES} bytes, got {len(payload)}",
                                 int(cls.TYPE))
        return cls(payload[0], payload[1:].decode("utf-8", errors="replace"))


_SIM_TRUTH = struct.Struct("<I5d")


@dataclass(frozen=True, slots=True)
class SimTruth:
    """SIM_TRUTH (0x7F): the simulated board's ground truth. A real board never sends it.

    Payload (44 bytes); object state in the gripper frame G::

        off  size  field
        0    u32   t_us     board time, µs (same clock as SAMPLES.t_us)
        4    f64   q1       mm
        12   f64   q1_dot   mm/s
        20   f64   q2       mm
        28   f64   q2_dot   mm/s
        36   f64   lam      surface reflectance lambda, dimensionless
    """

    TYPE: ClassVar[MsgType] = MsgType.SIM_TRUTH
    t_us: int
    q1: float
    q1_dot: float
    q2: float
    q2_dot: float
    lam: float

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on ``t_us`` out of range."""
        _check_uint("t_us", self.t_us, 32)
        return _SIM_TRUTH.pack(self.t_us, self.q1, self.q1_dot, self.q2, self.q2_dot, self.lam)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse a SIM_TRUTH payload; raises :class:`MalformedError`."""
        _check_len(payload, _SIM_TRUTH.size, cls.TYPE)
        return cls(*_SIM_TRUTH.unpack(payload))
