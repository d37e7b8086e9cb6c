"""The board's clock as the host sees it: frame sequence numbers and the µs time stamps (no I/O).

One implementation, used by the stream decoder (sequence tracking), the daemon's pipeline and
the rerun logger's wire replay (board time):

* :func:`wrap_delta`: the signed difference of two u32 counters, the short way round.
* :class:`SeqTracker`: classifies each frame's ``seq`` against the last accepted one
  (PROTOCOL.md §2, §3): next, a gap, a reset (the sender restarted at 0), a duplicate (the same
  seq with the same bytes again) or out of order (an older or implausible seq). Only the first
  three are delivered; a reset is taken only where the spec says the sender restarts.
* :class:`BoardClock`: unwraps the board's u32 µs time into a monotonic int of µs.
"""

from __future__ import annotations

from enum import IntEnum

_U32 = 1 << 32
_HALF = 1 << 31
_MASK = _U32 - 1


def wrap_delta(a: int, b: int) -> int:
    """The signed difference ``a - b`` of two u32 board counters (µs or seq), taking the
    shorter way round: in ``[-2**31, 2**31)``. Unwrapped ``a`` near an unwrapped ``B`` whose
    raw value is ``b`` (or ``B`` itself: it is the same mod 2**32) is ``B + wrap_delta(a, b)``.
    """
    d = (a - b) % _U32
    return d - _U32 if d >= _HALF else d


class SeqEvent(IntEnum):
    """What :meth:`SeqTracker.update` made of a sequence number."""

    NEXT = 0          #: the expected next one, or the first after a reset of the tracker
    GAP = 1           #: ahead by 2..FORWARD_WINDOW: the frames in between were lost
    RESET = 2         #: the sender restarted (seq 0 out of turn, or a STATUS said so)
    RESYNC = 3        #: RESYNC_RUN consecutive out-of-order frames: their count is the sender's
    DUPLICATE = 4     #: a recent seq again with the same bytes: dropped
    OUT_OF_ORDER = 5  #: behind, or implausibly far ahead: dropped


#: events whose frame is delivered
DELIVERED = frozenset((SeqEvent.NEXT, SeqEvent.GAP, SeqEvent.RESET, SeqEvent.RESYNC))


class SeqTracker:
    """Wrap-safe classifier of the 32-bit per-sender frame counter (PROTOCOL.md §2).

    A step of ``d`` (mod 2**32) from the last accepted seq: ``d == 1`` is the next frame;
    ``2 <= d <= FORWARD_WINDOW`` a gap of ``d - 1`` lost frames. ``seq == 0`` otherwise is the
    sender restarting (§3: a board that is reset restarts its seq at 0), as is a frame out of
    turn that the caller marks ``restarted`` (a STATUS whose uptime went back). Anything else
    is not taken: a
    seq seen among the last ``RECENT`` accepted frames with the same bytes is a duplicate, the
    rest (an older frame replayed, or a jump beyond the window) is out of order. Neither moves
    the tracker, so the next in-order frame is no gap.

    A run of ``RESYNC_RUN`` out-of-order frames that count up by one among themselves is the
    sender's real count (the seq-0 frame of a reset was lost, or the last accepted seq was
    damage that passed the CRC): the tracker re-anchors on the last of them (:attr:`resyncs`).
    """

    FORWARD_WINDOW = 1 << 16
    """Largest forward step taken as a gap: 65 s of frames at 1 kHz. A corrupt seq that passed
    the CRC lands inside it with probability 2**-16, so a phantom rarely moves the tracker."""

    RECENT = 32
    """Accepted frames remembered (seq and bytes) to tell a duplicate from an out-of-order one."""

    RESYNC_RUN = 4
    """Consecutive out-of-order frames, counting up by one, that re-anchor the tracker."""

    __slots__ = ("_recent", "_run_last", "_run_len", "duplicates", "gaps", "last", "lost",
                 "out_of_order", "resets", "resyncs")

    def __init__(self) -> None:
        self.last: int | None = None
        self.gaps = 0
        self.lost = 0
        self.resets = 0
        self.resyncs = 0
        self.duplicates = 0
        self.out_of_order = 0
        self._recent: list[tuple[int, bytes] | None] = [None] * self.RECENT
        self._run_last = -1
        self._run_len = 0

    def update(self, seq: int, data: bytes = b"", *, restarted: bool = False) -> SeqEvent:
        """Classify ``seq`` (u32) of a frame whose wire bytes are ``data``; count the event.

        :param data: the frame's bytes, compared to tell a duplicate from an out-of-order frame.
        :param restarted: the frame itself says the sender restarted (a STATUS with an uptime
            below the previous one's).
        """
        last = self.last
        ev = SeqEvent.NEXT
        if last is not None:
            d = (seq - last) & _MASK
            if restarted and d != 1:     # (in turn, the count itself says it did not restart)
                ev = SeqEvent.RESET
                self.resets += 1
                self._run_len = 0
            elif d != 1:
                if 2 <= d <= self.FORWARD_WINDOW:
                    ev = SeqEvent.GAP
                    self.gaps += 1
                    self.lost += d - 1
                elif seq == 0:
                    ev = SeqEvent.RESET
                    self.resets += 1
                else:
                    prev = self._recent[seq % self.RECENT]
                    if prev is not None and prev[0] == seq and prev[1] == data:
                        self.duplicates += 1
                        return SeqEvent.DUPLICATE
                    if seq == ((self._run_last + 1) & _MASK) and self._run_len:
                        self._run_len += 1
                    else:
                        self._run_len = 1
                    self._run_last = seq
                    if self._run_len < self.RESYNC_RUN:
                        self.out_of_order += 1
                        return SeqEvent.OUT_OF_ORDER
                    ev = SeqEvent.RESYNC
                    self.resyncs += 1
                self._run_len = 0
        self.last = seq
        self._recent[seq % self.RECENT] = (seq, data)
        return ev

    def reset(self) -> None:
        """Forget the last sequence number (after a reconnect): the next frame starts afresh."""
        self.last = None
        self._run_len = 0
        self._recent = [None] * self.RECENT


class BoardClock:
    """Unwraps the board's u32 µs clock (wraps every 71.6 min) into a monotonic int of µs.

    :attr:`us` is the unwrapped time of the anchor, :attr:`raw` its u32 value (None: no anchor
    yet). Steps are taken modulo 2**32 the short way round, so consecutive stamps must be less
    than 2**31 µs (35.8 min) apart. The first value equals the first raw value.
    """

    __slots__ = ("raw", "us")

    def __init__(self) -> None:
        self.raw: int | None = None
        self.us = 0

    def step(self, t_raw: int) -> int | None:
        """Signed µs from the anchor to ``t_raw`` (short way round); None without an anchor."""
        return None if self.raw is None else wrap_delta(t_raw, self.raw)

    def advance(self, t_raw: int, d: int) -> int:
        """Move the anchor to ``t_raw``, ``d`` µs (from :meth:`step`) after the old one."""
        self.raw = t_raw
        self.us += d
        return self.us

    def restart(self, t_raw: int) -> int:
        """Anchor at ``t_raw`` as a new origin: the unwrapped time restarts from the raw value
        (the board rebooted, or the first stamp)."""
        self.raw = t_raw
        self.us = t_raw
        return t_raw

    def anchor(self, t_us: int) -> None:
        """Anchor at an already unwrapped time ``t_us`` (from an estimate's ``t_board_us``)."""
        self.raw = t_us & _MASK
        self.us = t_us

    def unwrap(self, t_raw: int) -> int:
        """Board time ``t_raw`` (u32, µs) -> unwrapped µs, moving the anchor to it. A small
        backward step (out-of-order input) is returned as a smaller value, not as a wrap."""
        d = self.step(t_raw)
        return self.restart(t_raw) if d is None else self.advance(t_raw, d)

    def at(self, t_raw: int) -> int:
        """Unwrapped µs of another stamp ``t_raw`` near the anchor, without moving it (the
        SIM_TRUTH of a sweep against its SAMPLES); ``t_raw`` itself without an anchor."""
        return t_raw if self.raw is None else self.us + wrap_delta(t_raw, self.raw)

    def reset(self) -> None:
        """Forget the anchor (after a board reset or a reconnect)."""
        self.raw = None
        self.us = 0


TimestampUnwrapper = BoardClock
"""The board clock under the name of its :meth:`~BoardClock.unwrap` use."""
