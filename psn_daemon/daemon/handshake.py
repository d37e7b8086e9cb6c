"""The board handshake: STOP (in case it is still streaming), GET_INFO until INFO arrives,
check INFO against the config, then START at the configured rate and wait for its ACK.

All received bytes go through the :class:`~psn_daemon.daemon.pipeline.Pipeline`, so frames
arriving meanwhile (a board still streaming from a previous session) are decoded, counted and
recorded like any others, and the INFO is checked by the same code replay uses.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from firmware_protocol import Ack, ErrorCode, GetInfo, Info, Nack, Start, Stop, encode_frame
from firmware_protocol.messages import MsgType
from psn_daemon.daemon.pipeline import Pipeline
from psn_daemon.errors import HandshakeError, LinkTimeoutError
from psn_daemon.link.base import Link

log = logging.getLogger(__name__)

#: GET_INFO is repeated this often while waiting (a board that is booting may miss one), s
RESEND_S = 0.5
#: poll granularity while waiting for replies, s
POLL_S = 0.02


class Commander:
    """Numbers and sends host-to-board commands (the host's own u32 sequence)."""

    def __init__(self, link: Link) -> None:
        self.link = link
        self.seq = 0

    def send(self, msg: object) -> int:
        """Encode and write ``msg``; returns the sequence number it carried."""
        seq = self.seq
        self.link.write(encode_frame(msg, seq))  # type: ignore[arg-type]
        self.seq = (seq + 1) & 0xFFFFFFFF
        return seq


def pump(link: Link, pipeline: Pipeline, timeout_s: float) -> None:
    """Read what arrives within ``timeout_s`` and feed it to the pipeline."""
    data = link.read(timeout_s)
    if data:
        pipeline.feed(data, time.monotonic_ns())


def start_message(pipeline: Pipeline) -> Start:
    """START for the config: rate, channel mask of the sensors' channels, gain mode."""
    board = pipeline.board
    rate = board.rate_hz if board.rate_hz is not None else pipeline.cfg.filter.rate_hz
    mask = 0
    for ch in pipeline.channels:
        mask |= 1 << ch
    return Start(rate_hz=round(rate), channel_mask=mask, auto_gain=board.gain_mode == "auto",
                 fixed_gain_idx=board.gain_idx if board.gain_mode == "fixed" else 0)


def handshake(link: Link, pipeline: Pipeline, cmd: Commander,
              clock: Callable[[], float] = time.monotonic,
              poll: Callable[[], None] | None = None) -> Info:
    """Identify the board and start it streaming.

    :param poll: called between reads (the daemon ticks its watchdog there and may raise to
        abandon the handshake on a stop request).

    :raises LinkTimeoutError: no INFO or no reply to START within
        ``board.handshake_timeout_s`` (the board is absent, booting or deaf: retried by the
        caller with backoff).
    :raises HandshakeError: the board's INFO or protocol version does not match the config,
        or it refused GET_INFO/START for a reason retrying cannot fix.
    :raises LinkIOError: the port failed meanwhile.
    """
    timeout = pipeline.board.handshake_timeout_s
    deadline = clock() + timeout
    cmd.send(Stop())
    pump(link, pipeline, POLL_S)
    pipeline.replies.clear()
    info: Info | None = None
    resend_at = 0.0
    while info is None:
        now = clock()
        if now >= deadline:
            raise LinkTimeoutError(f"{link.url}: no INFO from the board within {timeout:g} s")
        if now >= resend_at:
            get_seq = cmd.send(GetInfo())
            resend_at = now + RESEND_S
        pump(link, pipeline, min(POLL_S, max(0.0, deadline - now)))
        if poll is not None:
            poll()
        while pipeline.replies:
            r = pipeline.replies.popleft()
            if isinstance(r, Info):
                info = r
            elif isinstance(r, Nack) and r.cmd_type == MsgType.GET_INFO:
                _refused(r, "GET_INFO", get_seq)
    start = start_message(pipeline)
    retried = False
    seq = cmd.send(start)
    while True:
        now = clock()
        if now >= deadline:
            raise LinkTimeoutError(f"{link.url}: no reply to START within {timeout:g} s")
        pump(link, pipeline, min(POLL_S, max(0.0, deadline - now)))
        if poll is not None:
            poll()
        while pipeline.replies:
            r = pipeline.replies.popleft()
            if isinstance(r, Ack) and r.cmd_type == MsgType.START and r.cmd_seq == seq:
                log.info("board %d streaming at %d Hz, channel mask 0x%X, %s gain",
                         info.board_id, start.rate_hz, start.channel_mask,
                         "auto" if start.auto_gain else f"fixed index {start.fixed_gain_idx}")
                return info
            if isinstance(r, Nack) and r.cmd_type == MsgType.START and r.cmd_seq == seq:
                if r.code == ErrorCode.BAD_STATE and not retried:
                    retried = True
                    cmd.send(Stop())
                    seq = cmd.send(start)
                    continue
                _refused(r, "START", seq, start)


def _refused(r: Nack, what: str, seq: int, start: Start | None = None) -> None:
    detail = ""
    if r.code == ErrorCode.VERSION_MISMATCH:
        detail = f"; the board speaks protocol version {r.detail}"
    elif r.code == ErrorCode.BAD_ARGUMENT and start is not None:
        detail = (f"; the config asks for {start.rate_hz} Hz on channel mask "
                  f"0x{start.channel_mask:X} (field at payload offset {r.detail})")
    raise HandshakeError(f"the board refused {what} (seq {seq}): {r.code.name}{detail}")
