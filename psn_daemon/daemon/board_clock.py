"""The board's time and sequence as the filter sees them, and the restarts they reveal (no I/O).

The board stamps every SAMPLES with its u32 µs clock ``t_us``; the estimate's time is that clock
unwrapped (:class:`firmware_protocol.clock.BoardClock`), never the host's receive time. Besides
the wrap, the stamps tell of two things that restart the supervisor (its tracks are dropped and
the data acquire the object again):

- a step back in time, or the frame sequence restarting (the decoder's
  :class:`firmware_protocol.clock.SeqTracker` says so): the board rebooted
  (``counters.reboots``);
- a forward step longer than ``filter.max_gap_s``: no prediction across such a gap is worth
  keeping (``counters.time_gaps``).

A sequence gap (frames lost on the line) is only a longer prediction: the next estimate is
flagged ``SEQ_GAP``. Duplicate and out-of-order frames are dropped by the decoder.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_protocol.clock import BoardClock, SeqEvent
from psn_daemon.daemon.counters import PipelineCounters


class BoardTime:
    """The unwrapped board clock of one pipeline.

    :param counters: the pipeline's counters (``reboots``, ``time_gaps`` are bumped here).
    :param restart: called with a reason when the supervisor must restart.
    """

    def __init__(self, counters: PipelineCounters, restart: Callable[[str], None]) -> None:
        self.counters = counters
        self.restart = restart
        self._clock = BoardClock()
        #: the unwrapped board time of the last SAMPLES, µs
        self.t_us = 0
        #: frames were lost since the last estimate (see :meth:`take_gap`)
        self.seq_gap = False

    def sequence(self, event: SeqEvent, seq: int) -> None:
        """A frame's sequence event (not ``NEXT``): a restart is a reboot, the rest a gap."""
        if event == SeqEvent.RESET:
            self.reboot(f"sequence number restarted at {seq}")
        else:
            self.seq_gap = True

    def take_gap(self) -> bool:
        """Whether frames were lost since the last call (the estimate's ``SEQ_GAP``)."""
        gap, self.seq_gap = self.seq_gap, False
        return gap

    def update(self, t_raw: int, max_gap_s: float) -> int:
        """Take the SAMPLES stamp ``t_raw`` (u32 µs); returns the unwrapped µs. A step back (a
        reboot) or forward by more than ``max_gap_s`` (s) restarts the supervisor."""
        clk = self._clock
        d = clk.step(t_raw)
        if d is None:
            self.t_us = clk.restart(t_raw)
        elif d < 0:
            self.counters.reboots += 1
            self.restart(f"board reboot detected (time went back from {clk.raw} to {t_raw} µs)")
            self.t_us = clk.restart(t_raw)
        else:
            if d > max_gap_s * 1e6:
                self.counters.time_gaps += 1
                self.restart(f"gap of {d * 1e-6:.3f} s in board time (max_gap_s {max_gap_s:g})")
            self.t_us = clk.advance(t_raw, d)
        return self.t_us

    def at(self, t_raw: int) -> int:
        """Unwrapped µs of another stamp near the last SAMPLES (a SIM_TRUTH), without moving."""
        return self._clock.at(t_raw)

    def reboot(self, why: str) -> None:
        """The board rebooted (``why`` says how we know): forget the clock, restart."""
        self.counters.reboots += 1
        self._clock.reset()
        self.restart(f"board reboot detected ({why})")

    def reset(self) -> None:
        """Forget the clock's origin (a new connection); the next stamp anchors it afresh."""
        self._clock.reset()
