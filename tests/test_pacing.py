"""The rerun logger's pacing (psn_daemon.viz.pacing): units of work start only in the gap after
a loop step, never wait for a loop that does not run, and never stall a burst of steps."""

from __future__ import annotations

import pytest

from psn_daemon.viz import pacing
from psn_daemon.viz.pacing import GapPacer, PacedStream, StepMark

pytestmark = pytest.mark.skipif(not hasattr(__import__("os"), "memfd_create"),
                                reason="pacing needs memfd_create (Linux)")


class FakeLoop:
    """A 1 kHz loop on a fake clock: a step of ``busy_s`` at the start of every period; the
    pacer's sleeps advance the clock (and the loop)."""

    def __init__(self, mark: StepMark, period_s: float = 1e-3, busy_s: float = 1e-4,
                 stop_at: float = float("inf")) -> None:
        self.mark, self.period_s, self.busy_s, self.stop_at = mark, period_s, busy_s, stop_at
        self.now = 0.0
        self._next_end = busy_s

    def clock(self) -> float:
        return self.now

    def advance(self, dt: float) -> None:
        self.now += dt
        while self._next_end <= self.now and self._next_end < self.stop_at:
            self.mark.step()
            self._next_end += self.period_s

    def in_step(self) -> bool:
        """Whether the loop is mid-step now."""
        return self.now < self.stop_at and (self.now % self.period_s) < self.busy_s - 1e-9


@pytest.fixture
def mark():
    m = StepMark()
    yield m
    m.close()


def test_units_start_in_the_gap_after_a_step(mark: StepMark) -> None:
    loop = FakeLoop(mark)
    pacer = GapPacer(mark.fd, clock=loop.clock, sleep=loop.advance)
    starts = []
    for _ in range(400):
        pacer()
        starts.append(loop.now)
        assert not loop.in_step()
        loop.advance(150e-6)                   # a unit of work
    phases = [t % 1e-3 for t in starts]
    # Within the budget (half the period) after a step's end, which came POLL_S or less before.
    assert all(1e-4 - 1e-9 <= p <= 1e-4 + pacing.POLL_S + 0.5e-3 + 1e-9 for p in phases), phases
    assert pacer.period_s == pytest.approx(1e-3, rel=0.05)
    # Several units share a gap: the logger is not slowed to one unit per step.
    assert loop.now < 400 * 1e-3 * 0.75


def test_an_idle_loop_does_not_hold_the_logger(mark: StepMark) -> None:
    loop = FakeLoop(mark, stop_at=5e-3)       # the board stops after 5 steps
    pacer = GapPacer(mark.fd, clock=loop.clock, sleep=loop.advance)
    for _ in range(20):
        pacer()
        loop.advance(150e-6)
    t_idle = loop.now
    assert t_idle < 5e-3 + pacing.IDLE_S + 20 * 1e-3    # at most one IDLE_S wait
    for _ in range(200):                      # idle: no waiting at all
        pacer()
        loop.advance(150e-6)
    assert loop.now == pytest.approx(t_idle + 200 * 150e-6)


def test_the_loop_starting_again_is_paced_again(mark: StepMark) -> None:
    loop = FakeLoop(mark, stop_at=0.0)         # idle at first
    pacer = GapPacer(mark.fd, clock=loop.clock, sleep=loop.advance)
    pacer()
    loop.advance(pacing.IDLE_S * 2)
    waits = pacer.waits
    pacer()
    assert pacer.waits == waits               # still idle
    loop.stop_at = float("inf")
    loop._next_end = loop.now + 0.3e-3
    loop.advance(0.4e-3)                      # a step ends
    pacer()
    assert pacer.waits == waits + 1           # a step was seen: wait for the next gap
    assert not loop.in_step()


def test_the_count_is_shared_between_processes(mark: StepMark) -> None:
    import os
    import subprocess
    import sys

    code = ("import sys, time; from psn_daemon.viz.pacing import GapPacer; "
            "p = GapPacer(int(sys.argv[1])); t = time.monotonic(); p(); "
            "print(p.waits, round(time.monotonic() - t, 3))")
    child = subprocess.Popen([sys.executable, "-c", code, str(mark.fd)], pass_fds=(mark.fd,),
                             stdout=subprocess.PIPE, text=True, env=os.environ)
    import time

    for _ in range(300):                      # steps at ~1 kHz until the child has returned
        mark.step()
        time.sleep(1e-3)
        if child.poll() is not None:
            break
    out = child.communicate(timeout=10)[0].split()
    assert out[0] == "1" and float(out[1]) < pacing.IDLE_S     # woke on a step, not the timeout


def test_paced_stream_paces_data_calls_only() -> None:
    calls: list[str] = []

    class Rec:
        def log(self, *a: object, **k: object) -> str:
            calls.append("log")
            return "logged"

        def send_columns(self, *a: object, **k: object) -> None:
            calls.append("send_columns")

        def send_record_batch(self, *a: object, **k: object) -> None:
            calls.append("send_record_batch")

        def flush(self) -> None:
            calls.append("flush")

    s = PacedStream(Rec(), lambda: calls.append("pace"))
    assert s.log("/a", 1) == "logged"
    s.send_columns("/a", [], [])
    s.send_record_batch(None)
    s.flush()
    assert calls == ["pace", "log", "pace", "send_columns", "pace", "send_record_batch", "flush"]
