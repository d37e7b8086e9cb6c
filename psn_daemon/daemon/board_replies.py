"""What the board says besides its data: INFO, command replies, STATUS and LOG frames (no I/O).

ACK and NACK (and INFO, which the pipeline also adopts) wait in a bounded queue for the
handshake (:mod:`psn_daemon.daemon.handshake`), oldest first; a NACK is also counted
(``counters.nacks``) and published as a WARN event. The latest STATUS is kept for the live
loop's health and status line. A LOG goes to the ``psn_daemon.board`` logger at its level
(``counters.board_logs``). :func:`describe_info` is the INFO's log line.
"""

from __future__ import annotations

import logging
from collections import deque

from firmware_protocol.messages import Ack, Info, Log, Nack, Status
from psn_daemon.daemon.counters import PipelineCounters
from psn_daemon.daemon.fanout import SinkFanout

board_log = logging.getLogger("psn_daemon.board")

#: the logging levels a board LOG may carry as they are (anything else is logged as INFO)
_LEVELS = (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR)


def describe_info(info: Info) -> str:
    """One line on the board an INFO describes: id, channels, ADC, gains, firmware."""
    return (f"board {info.board_id}: {info.n_channels} channels, {info.adc_bits}-bit ADC, "
            f"{info.full_scale_mv:g} mV full scale, gains {list(info.gains)}, fw "
            f"{'.'.join(map(str, info.firmware_version))}"
            f"{' (simulated)' if info.simulated else ''}")


class BoardReplies:
    """The board's non-data frames for one pipeline.

    :param counters: the pipeline's counters (``nacks``, ``board_logs``).
    :param fanout: where a NACK is published as an event.
    """

    def __init__(self, counters: PipelineCounters, fanout: SinkFanout) -> None:
        self.counters = counters
        self.fanout = fanout
        #: control replies (INFO, ACK, NACK) for the handshake, oldest first
        self.queue: deque[object] = deque(maxlen=64)
        #: the board's latest STATUS (None before the first)
        self.last_status: Status | None = None

    def take(self, msg: object) -> None:
        """Handle one decoded frame that is neither SAMPLES nor SIM_TRUTH (INFO: the pipeline
        queues it itself); other types are ignored."""
        if type(msg) is Status:
            self.last_status = msg
        elif type(msg) is Ack:
            self.queue.append(msg)
        elif type(msg) is Nack:
            self.counters.nacks += 1
            self.queue.append(msg)
            self.fanout.event("WARN", f"board refused command 0x{msg.cmd_type:02X} (seq "
                                      f"{msg.cmd_seq}): {msg.code.name}, detail {msg.detail}")
        elif type(msg) is Log:
            self.counters.board_logs += 1
            board_log.log(int(msg.level) if msg.level in _LEVELS else logging.INFO,
                          "board: %s", msg.text)
