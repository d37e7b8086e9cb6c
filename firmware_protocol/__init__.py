"""PSN board-host wire protocol: message dataclasses, framer, streaming decoder.

The specification is ``PROTOCOL.md`` next to this file; the firmware-side C codec is in ``c/``
and the shared test vectors in ``vectors/``. Nothing here does I/O.

Typical host use::

    from firmware_protocol import StreamDecoder, encode_frame, Start, Samples

    port.write(encode_frame(Start(rate_hz=1000, channel_mask=0xF), seq=0))
    dec = StreamDecoder()
    for frame in dec.feed(port.read(4096)):
        if isinstance(frame.msg, Samples):
            ...
"""

from .clock import BoardClock, SeqEvent, SeqTracker, TimestampUnwrapper, wrap_delta
from .commands import (
    BOARD_TO_HOST,
    HOST_TO_BOARD,
    MESSAGE_CLASSES,
    GetInfo,
    Message,
    Ping,
    SetGain,
    Start,
    Stop,
)
from .errors import (
    CobsError,
    CrcError,
    EncodeError,
    FrameError,
    MalformedError,
    OversizeError,
    ProtocolError,
    ProtocolVersionError,
    TruncatedError,
    UnknownTypeError,
)
from .framing import (
    CRC_INIT,
    HEADER,
    MAX_ENCODED,
    MAX_PAYLOAD,
    MAX_RAW,
    MAX_WIRE,
    Frame,
    decode_frame,
    decode_segment,
    encode_frame,
    encode_raw,
)
from .messages import (
    ALL_CHANNELS,
    MAX_CHANNELS,
    MAX_GAINS,
    MAX_LOG_BYTES,
    PROTOCOL_VERSION,
    US_TO_S,
    Ack,
    BoardState,
    ChannelFlag,
    ErrorCode,
    Info,
    Log,
    LogLevel,
    MsgType,
    Nack,
    Samples,
    SimTruth,
    Status,
)
from .stream import VERSION_RUN, DecoderStats, StreamDecoder

__all__ = [
    "ALL_CHANNELS",
    "BOARD_TO_HOST",
    "CRC_INIT",
    "HEADER",
    "HOST_TO_BOARD",
    "MAX_CHANNELS",
    "MAX_ENCODED",
    "MAX_GAINS",
    "MAX_LOG_BYTES",
    "MAX_PAYLOAD",
    "MAX_RAW",
    "MAX_WIRE",
    "MESSAGE_CLASSES",
    "PROTOCOL_VERSION",
    "US_TO_S",
    "VERSION_RUN",
    "Ack",
    "BoardClock",
    "BoardState",
    "ChannelFlag",
    "CobsError",
    "CrcError",
    "DecoderStats",
    "EncodeError",
    "ErrorCode",
    "Frame",
    "FrameError",
    "GetInfo",
    "Info",
    "Log",
    "LogLevel",
    "MalformedError",
    "Message",
    "MsgType",
    "Nack",
    "OversizeError",
    "Ping",
    "ProtocolError",
    "ProtocolVersionError",
    "Samples",
    "SeqEvent",
    "SeqTracker",
    "SetGain",
    "SimTruth",
    "Start",
    "Status",
    "Stop",
    "StreamDecoder",
    "TimestampUnwrapper",
    "TruncatedError",
    "UnknownTypeError",
    "decode_frame",
    "decode_segment",
    "encode_frame",
    "encode_raw",
    "wrap_delta",
]
