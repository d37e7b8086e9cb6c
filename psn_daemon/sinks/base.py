"""The sink interface: everything downstream of the EKF implements :class:`Sink`.

The real-time loop calls these hooks once per frame; implementations must return within a few
microseconds (enqueue, don't work): a slow sink must never stall the 1 kHz loop. Work happens in
the sink's own thread. ``close()`` drains everything queued and is safe to call twice.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.estimation.ekf import GATED, OUT_OF_MODEL, USED
from psn_daemon.messages import Estimate, EstimateFlag

#: estimates that always get a full StepDetail (see :class:`DetailSchedule`)
NOTABLE = int(EstimateFlag.REINIT | EstimateFlag.OUT_OF_MODEL | EstimateFlag.GATED
              | EstimateFlag.SATURATED | EstimateFlag.NO_UPDATE)


@dataclass(frozen=True, eq=False, slots=True)
class StepDetail:
    """Per-sensor detail of one step, for sinks that ask (calibration capture, the Zenoh sink that
    publishes it for observers, the offline rerun view of a replay). Each field is a sequence of
    m plain Python numbers in the config's sensor order, built fresh for this step (a sink may
    keep it): the loop builds it without numpy because it runs at 1 kHz (numpy's per-call
    overhead dominates arrays of m numbers).

    A sink that asks for detail at ``detail_rate_hz`` gets one at that rate of board time and on
    every notable step (re-initialisation, a sensor out of model, gated or saturated, no update,
    a gain switch) and the step after it; on the other steps its ``detail`` is None.

    :param counts: raw ADC counts (0 where the channel is absent from the sweep);
    :param gain_idx: gain index per channel;
    :param signal: calibrated signal, mV (NaN where no sample);
    :param h_pred: predicted measurement h(x) at the prior, mV (NaN where out of model);
    :param innovation: y - h(x), mV (NaN where not used);
    :param status: the EKF's code per sensor (``USED``, ``MISSING``, ``OUT_OF_MODEL``,
        ``GATED``, ``REJECTED`` of :mod:`psn_daemon.estimation.ekf`);
    :param loop_us: the longest loop time (decode through every sink's hook) of the steps since
        the previous detail, µs; NaN on the first. A step's own time is only known after its
        hooks, and the maximum over the gap means a spike is never skipped.
    """

    counts: Sequence[int]
    gain_idx: Sequence[int]
    signal: Sequence[float]
    h_pred: Sequence[float]
    innovation: Sequence[float]
    status: Sequence[int]
    loop_us: float

    @property
    def used(self) -> NDArray[np.bool_]:
        """Mask (m,) of the sensors that entered the update."""
        return np.asarray(self.status) == USED

    @property
    def out_of_model(self) -> NDArray[np.bool_]:
        """Mask (m,) of the sensors outside the model's domain at the prior."""
        return np.asarray(self.status) == OUT_OF_MODEL

    @property
    def gated(self) -> NDArray[np.bool_]:
        """Mask (m,) of the sensors rejected by the Mahalanobis gate."""
        return np.asarray(self.status) == GATED


class DetailSchedule:
    """Which steps get a full per-sensor detail: one per period of board time at ``rate_hz``
    (None: every step), every notable step (a flag of :data:`NOTABLE`, or a gain index that
    changed) and the step after a notable one, so that its end shows too (edges in events).
    Used by the loop for :class:`StepDetail` and by the Zenoh sink for the detail it publishes,
    so both thin the same way.

    :param rate_hz: detail rate, Hz of board time; None or 0: every step.
    """

    def __init__(self, rate_hz: float | None) -> None:
        self.period_us = round(1e6 / rate_hz) if rate_hz else 0
        self._k: int | None = None
        self._last_gains: Sequence[int] | None = None
        self._was_notable = False

    def due(self, t_us: int, flags: int, gains: Sequence[int]) -> bool:
        """Whether the step at board time ``t_us`` (µs) with these estimate ``flags`` and gain
        indices gets a detail. Call once per step, in order."""
        period = self.period_us
        k = t_us // period if period else None
        notable = bool(flags & NOTABLE) or gains != self._last_gains
        self._last_gains = gains
        due = k is None or k != self._k or notable or self._was_notable
        if due:
            self._k = k
        self._was_notable = notable
        return due


class Sink:
    """Base class; every hook is optional. Hooks are called from the real-time loop thread."""

    name = "sink"

    def on_raw(self, wire: bytes, t_host_ns: int) -> None:
        """A received frame's wire bytes (COBS-encoded, with delimiter) and its receive time."""

    def on_estimate(self, est: Estimate, detail: StepDetail | None = None) -> None:
        """One estimate; ``detail`` is given only to sinks that ask (``wants_detail``)."""

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        """A state change (connect, disconnect, re-init, health change...). level: INFO/WARN/ERROR."""

    def on_truth(self, t_board_us: int, x_true: NDArray[np.float64]) -> None:
        """Simulator truth ``[q1, q1_dot, q2, q2_dot, lambda]`` at a board time (SIM_TRUTH)."""

    def on_resync(self, t_host_ns: int) -> None:
        """The loop reset the pipeline for a new connection (``Pipeline.resync``) at this host
        time; a recorder marks the point so that replay repeats it."""

    def on_reconfig(self, t_host_ns: int, cfg: object) -> None:
        """The loop applied a reloaded config's filter tuning (SIGHUP) at this host time;
        ``cfg`` is the re-read :class:`~psn_daemon.config.types.PsnConfig` (its ``text`` the
        YAML). A recorder marks the point so that replay swaps the tuning there too."""

    wants_detail = False
    #: False: the sink takes the simulator's truth from the raw SIM_TRUTH frames (``on_raw``),
    #: and the loop does not build the array for ``on_truth``
    wants_truth = True
    #: with ``wants_detail``: detail at this rate of board time (and on notable steps), Hz;
    #: None: on every step
    detail_rate_hz: float | None = None

    def close(self) -> None:
        """Flush and release; idempotent."""
