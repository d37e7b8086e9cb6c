"""Exception tree of the board-host wire protocol.

Every class subclasses :class:`ValueError` (through :class:`ProtocolError`), so callers may catch
either the protocol type or the builtin, python-can style.

Two families:

* :class:`EncodeError`: the *caller* asked to encode something the protocol cannot carry (a gain
  index out of range, a 70-channel frame, a 300-byte log line). Always raised.
* :class:`FrameError` and its subclasses: *received bytes* are bad. The pure framer
  :func:`firmware_protocol.decode_frame` **returns** these as its typed "reason" result and never
  raises them; :class:`firmware_protocol.StreamDecoder` counts them in its stats. The single
  exception is :class:`ProtocolVersionError`, which the stream decoder raises once a peer
  speaking another protocol version is a fact (a configuration fault); a lone frame of another
  version is line noise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .framing import Frame


class ProtocolError(ValueError):
    """Base of every error the protocol package raises or returns on purpose."""


class EncodeError(ProtocolError):
    """A message cannot be encoded: a field is out of range or a sequence has the wrong length."""


class FrameError(ProtocolError):
    """Received bytes do not form a valid frame. Returned (not raised) by the pure framer."""


class CobsError(FrameError):
    """The bytes between two 0x00 delimiters are not valid COBS."""


class TruncatedError(FrameError):
    """A COBS-valid frame is too short to hold the 6-byte header and the 2-byte CRC."""


class CrcError(FrameError):
    """The CRC-16/CCITT-FALSE of a frame does not match (corruption on the line)."""


class OversizeError(FrameError):
    """More bytes arrived without a 0x00 delimiter than the longest legal frame can hold."""


class UnknownTypeError(FrameError):
    """A CRC-valid frame of this protocol version carries a message type this side does not know."""

    def __init__(self, msg_type: int, seq: int) -> None:
        self.msg_type = msg_type
        self.seq = seq
        super().__init__(f"unknown message type 0x{msg_type:02X} (seq {seq})")


class MalformedError(FrameError):
    """A CRC-valid frame of a known type whose payload has the wrong length or an illegal value."""

    def __init__(self, message: str, msg_type: int | None = None, seq: int | None = None) -> None:
        self.msg_type = msg_type
        self.seq = seq
        super().__init__(message)


class ProtocolVersionError(FrameError):
    """A CRC-valid frame carries a protocol version other than this side's.

    :ivar got: the version byte in the received frame.
    :ivar expected: this side's :data:`firmware_protocol.PROTOCOL_VERSION`.
    :ivar msg_type: the received frame's message type byte.
    :ivar seq: the received frame's sequence number.
    :ivar frames: when raised by :meth:`StreamDecoder.feed`, the good frames decoded from the same
        call *before* the offending one (so nothing is lost); empty otherwise.
    :ivar pieces: when raised by :meth:`StreamDecoder.segments`, the ``(piece, frames)`` pairs
        completed in the same call, the offending piece last; empty otherwise.
    """

    def __init__(self, got: int, expected: int, msg_type: int = 0, seq: int = 0) -> None:
        self.got = got
        self.expected = expected
        self.msg_type = msg_type
        self.seq = seq
        self.frames: list[Frame] = []
        self.pieces: list[tuple[bytes, list[Frame]]] = []
        super().__init__(
            f"peer speaks protocol version {got}, this side speaks {expected} "
            f"(frame type 0x{msg_type:02X}, seq {seq}); update the firmware or the host"
        )
