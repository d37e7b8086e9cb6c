"""Keep the rerun logger's work in the real-time loop's idle time.

On a small host the logger's work slows every loop step it overlaps, even from the other core:
the two share caches and memory bandwidth (a memory-bound job on the second vCPU of the
reference VM doubles the loop's median; README.md § Live inspection in rerun, "Cost,
measured"). The loop is periodic, though: a step of ~100 µs every 1 ms, then nothing until the
next frame. So the logger works in small units (one rerun call each, a few hundred µs), and
starts them only in the gap after a step:

- daemon side, :class:`StepMark`: the rerun sink's hook, the last thing of each step, counts
  the step into 8 bytes of shared memory (a memfd): one store, no system call, no wake-up;
- logger side, :class:`GapPacer`: called before each unit, it returns while the current gap has
  budget left (half the step period after the step's end was seen), else it polls the count
  every :data:`POLL_S` until the next step has ended. With no step for :data:`IDLE_S` (no board,
  a stalled link) it stops waiting, so the logger never waits for a loop that does not run.

Linux only (``os.memfd_create``); elsewhere there is no pacing and the logger runs freely.
"""

from __future__ import annotations

import logging
import mmap
import os
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

#: how often the logger looks at the step count while it waits for a gap, s
POLL_S = 100e-6
#: no step for this long: the loop is idle, the logger goes ahead, s
IDLE_S = 0.02
#: the share of the step period after a step's end in which the logger starts units
BUDGET_SHARE = 0.5
#: the budget is at least this long, s (a fast loop still leaves room for one unit)
MIN_BUDGET_S = 300e-6


class StepMark:
    """The daemon's side: a step counter in shared memory (see the module docstring).

    :raises OSError: where there is no ``memfd_create`` (not Linux) or it fails.
    """

    def __init__(self) -> None:
        create = getattr(os, "memfd_create", None)
        if create is None:
            raise OSError("os.memfd_create is not available on this platform")
        self.fd = create("psn-loop-steps", 0)       # inheritable: it is passed to the logger
        os.ftruncate(self.fd, 8)
        self._mm = mmap.mmap(self.fd, 8)
        self._count = memoryview(self._mm).cast("Q")
        self._n = 0

    def step(self) -> None:
        """One loop step has ended (called from the loop thread)."""
        self._n += 1
        self._count[0] = self._n

    def close(self) -> None:
        self._count.release()
        self._mm.close()
        os.close(self.fd)


class GapPacer:
    """The logger's side: call it before each unit of work (see the module docstring).

    :param fd: the :class:`StepMark`'s file descriptor.
    :param clock: monotonic seconds (tests pass their own).
    :param sleep: the wait between polls (tests pass their own).
    """

    def __init__(self, fd: int, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self._mm = mmap.mmap(fd, 8, prot=mmap.PROT_READ)
        self._count = memoryview(self._mm).cast("Q")
        self._clock, self._sleep = clock, sleep
        self._gap_until = 0.0             # units may start until then
        self._seen = self._count[0]       # the count last seen to change ...
        self._seen_at = clock()           # ... and when
        self.period_s = 1e-3              # the loop's step period, estimated from the count
        self.waits = 0                    # units that waited for a gap (for tests, diagnostics)

    def __call__(self) -> None:
        now = self._clock()
        n = self._count[0]
        if n == self._seen:
            if now < self._gap_until:              # still in the gap whose start was seen
                return
            if now - self._seen_at >= IDLE_S:      # no step for a while: the loop is idle
                return
        # Wait for the next step to end (a step seen only now may have ended long ago).
        self.waits += 1
        start = now
        while True:
            self._sleep(POLL_S)
            now = self._clock()
            m = self._count[0]
            if m != n:
                steps = m - self._seen
                if steps > 0 and now - self._seen_at < 0.5:     # a fresh reading: the period
                    self.period_s += 0.2 * ((now - self._seen_at) / steps - self.period_s)
                self._seen, self._seen_at = m, now
                self._gap_until = now + max(MIN_BUDGET_S, BUDGET_SHARE * self.period_s)
                return
            if now - start >= IDLE_S:              # none came: idle until the next step
                self._seen, self._seen_at = m, start
                return

    def close(self) -> None:
        self._count.release()
        self._mm.close()


class PacedStream:
    """A :class:`rerun.RecordingStream` whose data calls wait for a gap first (the calls the
    writer makes: ``log``, ``send_columns``, ``send_record_batch``); everything else passes
    through."""

    def __init__(self, rec: object, pace: Callable[[], None]) -> None:
        self._rec = rec
        self._pace = pace

    def log(self, *args: object, **kwargs: object) -> object:
        self._pace()
        return self._rec.log(*args, **kwargs)                      # type: ignore[attr-defined]

    def send_columns(self, *args: object, **kwargs: object) -> object:
        self._pace()
        return self._rec.send_columns(*args, **kwargs)             # type: ignore[attr-defined]

    def send_record_batch(self, *args: object, **kwargs: object) -> object:
        self._pace()
        return self._rec.send_record_batch(*args, **kwargs)        # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self._rec, name)
