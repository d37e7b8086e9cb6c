"""Host-to-board commands of the PSN protocol (see ``PROTOCOL.md``).

Every command is answered by exactly one :class:`~firmware_protocol.Ack` or
:class:`~firmware_protocol.Nack` naming the command's type and sequence number. GET_INFO sends an
:class:`~firmware_protocol.Info` frame before its ACK.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar, Self

from .errors import EncodeError, MalformedError
from .messages import (
    ALL_CHANNELS,
    GAIN_AUTO_WIRE,
    MAX_CHANNELS,
    MAX_GAINS,
    Ack,
    Info,
    Log,
    MsgType,
    Nack,
    Samples,
    SimTruth,
    Status,
    _check_len,
    _check_uint,
)


def _empty(payload: bytes, msg_type: MsgType) -> None:
    if payload:
        raise MalformedError(f"{msg_type.name} takes no payload, got {len(payload)} bytes", int(msg_type))


class _EmptyCommand:
    """A command with an empty payload (GET_INFO, STOP): one encode/decode for both."""

    __slots__ = ()
    TYPE: ClassVar[MsgType]

    def encode(self) -> bytes:
        """Empty payload."""
        return b""

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse; raises :class:`MalformedError` on a non-empty payload."""
        _empty(payload, cls.TYPE)
        return cls()


@dataclass(frozen=True, slots=True)
class GetInfo(_EmptyCommand):
    """GET_INFO (0x81): ask for INFO. Empty payload. Reply: INFO, then ACK."""

    TYPE: ClassVar[MsgType] = MsgType.GET_INFO


_START = struct.Struct("<HQBB")
_GAIN_MODE_AUTO = 0
_GAIN_MODE_FIXED = 1


@dataclass(frozen=True, slots=True)
class Start:
    """START (0x82): begin streaming SAMPLES. Refused with BAD_STATE while streaming.

    Payload (12 bytes)::

        off  size  field
        0    u16   rate_hz          sweeps per second, 1..INFO.max_rate_hz
        2    u64   channel_mask     bit i enables channel i; non-zero, only bits < n_channels
        10   u8    gain_mode        0 auto gain, 1 fixed gain
        11   u8    fixed_gain_idx   gain index used when gain_mode = 1 (0 otherwise), < n_gains
    """

    TYPE: ClassVar[MsgType] = MsgType.START
    rate_hz: int
    channel_mask: int
    auto_gain: bool = True
    fixed_gain_idx: int = 0

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on a field out of range."""
        _check_uint("rate_hz", self.rate_hz, 16)
        if self.rate_hz == 0:
            raise EncodeError("rate_hz must be at least 1 Hz")
        _check_uint("channel_mask", self.channel_mask, MAX_CHANNELS)
        if self.channel_mask == 0:
            raise EncodeError("channel_mask must enable at least one channel")
        if not 0 <= self.fixed_gain_idx < MAX_GAINS:
            raise EncodeError(f"fixed_gain_idx={self.fixed_gain_idx} must be in 0..{MAX_GAINS - 1}")
        mode = _GAIN_MODE_AUTO if self.auto_gain else _GAIN_MODE_FIXED
        return _START.pack(self.rate_hz, self.channel_mask, mode, self.fixed_gain_idx)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse; raises :class:`MalformedError` on a wrong length or unknown gain mode."""
        _check_len(payload, _START.size, cls.TYPE)
        rate, mask, mode, idx = _START.unpack(payload)
        if mode not in (_GAIN_MODE_AUTO, _GAIN_MODE_FIXED):
            raise MalformedError(f"START gain_mode {mode} unknown", int(cls.TYPE))
        return cls(rate, mask, mode == _GAIN_MODE_AUTO, idx)


@dataclass(frozen=True, slots=True)
class Stop(_EmptyCommand):
    """STOP (0x83): stop streaming. Empty payload. ACKed also when already idle."""

    TYPE: ClassVar[MsgType] = MsgType.STOP


_SET_GAIN = struct.Struct("<BB")


@dataclass(frozen=True, slots=True)
class SetGain:
    """SET_GAIN (0x84): fix one channel's gain index, or return it to automatic gain.

    Payload (2 bytes)::

        off  size  field
        0    u8    channel    0..63, or 0xFF for all channels
        1    u8    gain_idx   0..15, or 0xFF for automatic gain (``gain_idx=None``)
    """

    TYPE: ClassVar[MsgType] = MsgType.SET_GAIN
    channel: int
    gain_idx: int | None

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` on a field out of range."""
        if self.channel != ALL_CHANNELS and not 0 <= self.channel < MAX_CHANNELS:
            raise EncodeError(f"channel={self.channel} must be in 0..63 or ALL_CHANNELS (0xFF)")
        if self.gain_idx is not None and not 0 <= self.gain_idx < MAX_GAINS:
            raise EncodeError(f"gain_idx={self.gain_idx} must be in 0..{MAX_GAINS - 1} or None (auto)")
        return _SET_GAIN.pack(self.channel, GAIN_AUTO_WIRE if self.gain_idx is None else self.gain_idx)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse; raises :class:`MalformedError` on a wrong length."""
        _check_len(payload, _SET_GAIN.size, cls.TYPE)
        ch, g = _SET_GAIN.unpack(payload)
        return cls(ch, None if g == GAIN_AUTO_WIRE else g)


_PING = struct.Struct("<I")


@dataclass(frozen=True, slots=True)
class Ping:
    """PING (0x85): liveness check. Payload: u32 token. Reply: ACK with ``detail = token``."""

    TYPE: ClassVar[MsgType] = MsgType.PING
    token: int

    def encode(self) -> bytes:
        """Payload bytes; raises :class:`EncodeError` if the token is not a u32."""
        _check_uint("token", self.token, 32)
        return _PING.pack(self.token)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse; raises :class:`MalformedError` on a wrong length."""
        _check_len(payload, _PING.size, cls.TYPE)
        return cls(_PING.unpack(payload)[0])


Message = Info | Samples | Status | Ack | Nack | Log | SimTruth | GetInfo | Start | Stop | SetGain | Ping
"""Any message the protocol carries."""

MESSAGE_CLASSES: dict[int, type] = {
    int(cls.TYPE): cls
    for cls in (Info, Samples, Status, Ack, Nack, Log, SimTruth, GetInfo, Start, Stop, SetGain, Ping)
}
"""Type byte -> dataclass, used by the framer."""

BOARD_TO_HOST = frozenset(t for t in MESSAGE_CLASSES if t < 0x80)
HOST_TO_BOARD = frozenset(t for t in MESSAGE_CLASSES if t >= 0x80)
