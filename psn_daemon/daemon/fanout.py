"""The pipeline's sinks, called safely: a sink that raises is counted and logged once per hook,
and the others still get every estimate. No I/O of its own, no maths.

Sinks receive ``on_raw`` for every delimited wire segment (good or not, and the dropped head of
an overlong run without a delimiter, so a recording keeps everything that arrived),
``on_estimate`` per SAMPLES frame (with a :class:`StepDetail` when one is due for the sinks that
ask), ``on_truth`` per SIM_TRUTH and ``on_event`` for state changes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np

from firmware_protocol.messages import SimTruth
from psn_daemon.daemon.counters import PipelineCounters
from psn_daemon.messages import Estimate
from psn_daemon.sinks.base import DetailSchedule, Sink, StepDetail

log = logging.getLogger("psn_daemon.daemon.pipeline")


def _implements(sink: object, hook: str) -> bool:
    """Whether ``sink`` has its own ``hook`` (not :class:`Sink`'s no-op)."""
    f = getattr(sink, hook, None)
    return f is not None and getattr(f, "__func__", f) is not getattr(Sink, hook)


class SinkFanout:
    """Hands raw segments, estimates, truth and events to every sink (see :class:`Sink`)."""

    def __init__(self, sinks: Sequence[Sink], counters: PipelineCounters) -> None:
        self.sinks: tuple[Sink, ...] = tuple(sinks)
        self.counters = counters
        #: sinks that implement on_raw / on_truth: the base class's no-op is not called per frame
        self.raw_sinks = tuple(s for s in self.sinks if _implements(s, "on_raw"))
        self.truth_sinks = tuple(s for s in self.sinks
                                 if _implements(s, "on_truth") and s.wants_truth)
        self.detail_sinks = tuple(s for s in self.sinks if s.wants_detail)
        #: full detail every this many µs of board time (0: every step); the fastest asker wins
        rates = [s.detail_rate_hz for s in self.detail_sinks]
        self.schedule = DetailSchedule(
            None if any(r is None for r in rates) or not rates
            else max(r for r in rates if r is not None))
        self._warned: set[tuple[int, str]] = set()

    def raw(self, wire: bytes, t_host_ns: int) -> None:
        for s in self.raw_sinks:
            try:
                s.on_raw(wire, t_host_ns)
            except Exception as exc:
                self.failed(s, "on_raw", exc)

    def truth(self, t_us: int, msg: SimTruth) -> None:
        """A simulated board's true state at board time ``t_us`` (unwrapped µs), as the
        estimate's ``x`` is laid out, to the sinks that want it."""
        if not self.truth_sinks:
            return
        x = np.array((msg.q1, msg.q1_dot, msg.q2, msg.q2_dot, msg.lam))
        for s in self.truth_sinks:
            try:
                s.on_truth(t_us, x)
            except Exception as exc:
                self.failed(s, "on_truth", exc)

    def estimate(self, est: Estimate, detail: Callable[[], StepDetail] | None) -> None:
        """``detail`` builds the step's :class:`StepDetail` when one is due (None: not due)."""
        if self.detail_sinks:
            d = detail() if detail is not None else None
            for sk in self.sinks:
                try:
                    sk.on_estimate(est, d if sk.wants_detail else None)
                except Exception as exc:
                    self.failed(sk, "on_estimate", exc)
        else:
            for sk in self.sinks:
                try:
                    sk.on_estimate(est)
                except Exception as exc:
                    self.failed(sk, "on_estimate", exc)

    def event(self, level: str, text: str, t_board_us: int | None = None) -> None:
        """A state change: one log line and one ``on_event`` per sink."""
        log.log(logging.ERROR if level == "ERROR" else logging.WARNING if level == "WARN"
                else logging.INFO, "%s", text)
        for s in self.sinks:
            try:
                s.on_event(t_board_us, level, text)
            except Exception as exc:
                self.failed(s, "on_event", exc)

    def resync(self, t_host_ns: int) -> None:
        for s in self.sinks:
            hook = getattr(s, "on_resync", None)
            if hook is not None:
                try:
                    hook(t_host_ns)
                except Exception as exc:
                    self.failed(s, "on_resync", exc)

    def failed(self, sink: Sink, hook: str, exc: Exception) -> None:
        """A sink raised: count it, log the first failure per sink and hook, carry on (a broken
        sink must not stop the estimates reaching the others)."""
        self.counters.sink_errors += 1
        key = (id(sink), hook)
        if key not in self._warned:
            self._warned.add(key)
            log.error("sink %s failed in %s (further failures counted, not logged): %r",
                      getattr(sink, "name", type(sink).__name__), hook, exc)
