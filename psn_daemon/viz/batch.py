"""Plain data handed to the rerun writer: batches of columns and what opening the outputs
achieved. No rerun import here.

Board time is µs; the state is ``[q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]`` in G; signals
are mV.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from psn_daemon.errors import PsnError
from psn_daemon.estimation.ekf import GATED, OUT_OF_MODEL, USED

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The truth's time series are written at this rate at most (the gripper view at its own).
TRUTH_RATE_HZ = 200.0
TRUTH_PERIOD_US = round(1e6 / TRUTH_RATE_HZ)


class RrdWriteError(PsnError, OSError):
    """An .rrd file cannot be written (the message names it and why)."""


@dataclass(frozen=True, eq=False)
class EstimateColumns:
    """N estimates as columns. ``t_us`` board time (µs), ``x`` (N, 5), ``P`` (N, 5, 5);
    ``track`` (N,) the :class:`~psn_daemon.messages.TrackState` numbers (None: not known, as
    for an offline run of the bare filter or a daemon without a supervisor)."""

    t_us: IntArray
    x: FloatArray
    P: FloatArray
    nis: FloatArray
    n_used: IntArray
    health: IntArray
    flags: IntArray
    track: IntArray | None = None
    #: the recognised :class:`~psn_daemon.messages.ObjectClass` numbers and sizes (radius mm,
    #: orientation rad) (None: not known, as for estimates before stream format 4)
    object_class: IntArray | None = None
    size: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.t_us)

    @classmethod
    def from_estimates(cls, e: Sequence[Any]) -> EstimateColumns:
        """Columns of :class:`~psn_daemon.messages.Estimate` s (or decoded stream estimates,
        whose ``track`` may be None: then the whole column is None)."""
        n = len(e)
        tracks = [a.track for a in e]
        return cls(
            t_us=np.fromiter((a.t_board_us for a in e), dtype=np.int64, count=n),
            x=np.stack([a.x for a in e]) if n else np.zeros((0, 5)),
            P=np.stack([a.P for a in e]) if n else np.zeros((0, 5, 5)),
            nis=np.fromiter((a.nis for a in e), dtype=float, count=n),
            n_used=np.fromiter((a.n_used for a in e), dtype=np.int64, count=n),
            health=np.fromiter((int(a.health) for a in e), dtype=np.int64, count=n),
            flags=np.fromiter((int(a.flags) for a in e), dtype=np.int64, count=n),
            track=None if any(t is None for t in tracks)
            else np.fromiter((int(t) for t in tracks), dtype=np.int64, count=n),
            object_class=np.fromiter((int(getattr(a, "object_class", 0)) for a in e),
                                     dtype=np.int64, count=n),
            size=np.fromiter((float(getattr(a, "size", math.nan)) for a in e), dtype=float,
                             count=n))


@dataclass(frozen=True, eq=False)
class DetailColumns:
    """N per-sensor step details as columns, each (N, m) except ``t_us`` and ``loop_us`` (N,):
    the fields of :class:`~psn_daemon.sinks.base.StepDetail` (the detail the loop builds, and
    publishes as :class:`psn_daemon.publish.encoding.Detail`) at board times ``t_us``."""

    t_us: IntArray
    counts: NDArray[np.int64]
    gain_idx: NDArray[np.int64]
    signal: FloatArray
    h_pred: FloatArray
    innovation: FloatArray
    used: NDArray[np.bool_]
    out_of_model: NDArray[np.bool_]
    gated: NDArray[np.bool_]
    loop_us: FloatArray

    def __len__(self) -> int:
        return len(self.t_us)

    @classmethod
    def from_details(cls, t_us: Sequence[int], d: Sequence[Any]) -> DetailColumns:
        """Columns of details (StepDetail or the published Detail: sequences of m values each,
        with the EKF's status code per sensor) at board times ``t_us`` (µs)."""
        st = np.array([x.status for x in d], dtype=np.int64)
        return cls(t_us=np.asarray(t_us, dtype=np.int64),
                   counts=np.array([x.counts for x in d], dtype=np.int64),
                   gain_idx=np.array([x.gain_idx for x in d], dtype=np.int64),
                   signal=np.array([x.signal for x in d], dtype=float),
                   h_pred=np.array([x.h_pred for x in d], dtype=float),
                   innovation=np.array([x.innovation for x in d], dtype=float),
                   used=st == USED, out_of_model=st == OUT_OF_MODEL, gated=st == GATED,
                   loop_us=np.array([x.loop_us if x.loop_us is not None else math.nan for x in d],
                                    dtype=float))


@dataclass(frozen=True, eq=False)
class Batch:
    """What arrived for one device since the previous write, as columns (board time in µs)."""

    est: EstimateColumns | None = None
    det: DetailColumns | None = None
    truth_t_us: NDArray[np.int64] | None = None
    truth_x: NDArray[np.float64] | None = None
    ev_t_us: list[int] = field(default_factory=list)
    ev_level: list[str] = field(default_factory=list)
    ev_text: list[str] = field(default_factory=list)


@dataclass
class OpenInfo:
    """What opening the recording achieved: ``active`` is False when no output works."""

    active: bool = False
    problems: list[str] = field(default_factory=list)   # settings that could not be honoured
    announce: list[str] = field(default_factory=list)   # lines for the user (viewer command)
    url: str | None = None                              # gRPC URL a viewer connects to
    web_url: str | None = None
    rrd: str | None = None
    port: int | None = None


@dataclass(frozen=True)
class ViewScales:
    """Fixed plot ranges where auto-ranging would make a plot unreadable (the filter's start-up
    transient is orders of magnitude above the steady state).

    :param loop_max_us: top of the loop-time plot, µs (twice the sample period: an overrun shows
        as a clipped spike).
    :param innovation_mv: half-height of the innovation plot, mV.
    """

    loop_max_us: float = 2000.0
    innovation_mv: float = 10.0

    @classmethod
    def from_config(cls, rate_hz: float, r_diag: NDArray[np.float64]) -> ViewScales:
        return cls(loop_max_us=2e6 / rate_hz,
                   innovation_mv=float(max(5.0, 8.0 * np.sqrt(np.max(r_diag)))))
