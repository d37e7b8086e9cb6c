"""Plain data passed from the daemon to the rerun logger: batches of columns and what opening
the outputs achieved. No rerun import here, so the daemon's process never loads rerun.

Board time is µs; the state is ``[q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]`` in G; signals
are mV.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from psn_daemon.client import DATAGRAM, DATAGRAM_DTYPE
from psn_daemon.errors import PsnError
from psn_daemon.estimation.ekf import GATED, OUT_OF_MODEL, USED

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class RrdWriteError(PsnError, OSError):
    """An .rrd file cannot be written (the message names it and why)."""


@dataclass(frozen=True, eq=False)
class EstimateColumns:
    """N estimates as columns. ``t_us`` board time (µs), ``x`` (N, 5), ``P`` (N, 5, 5);
    ``track`` (N,) the :class:`~psn_daemon.messages.TrackState` numbers (None: not known, as
    for an offline run of the bare filter)."""

    t_us: IntArray
    x: FloatArray
    P: FloatArray
    nis: FloatArray
    n_used: IntArray
    health: IntArray
    flags: IntArray
    track: IntArray | None = None

    def __len__(self) -> int:
        return len(self.t_us)


@dataclass(frozen=True, eq=False)
class DetailColumns:
    """N step details as columns, each (N, m) except ``loop_us`` (N,). See ``StepDetail``."""

    counts: NDArray[np.int64]
    gain_idx: NDArray[np.int64]
    signal: FloatArray
    h_pred: FloatArray
    innovation: FloatArray
    used: NDArray[np.bool_]
    out_of_model: NDArray[np.bool_]
    gated: NDArray[np.bool_]
    loop_us: FloatArray
    #: (N,) rows whose step had a detail (the others are zeros and NaN, ``loop_us`` included)
    full: NDArray[np.bool_]

    @classmethod
    def from_status(cls, counts: Any, gain_idx: Any, signal: Any, h_pred: Any, innovation: Any,
                    status: Any, loop_us: Any, full: Any = None) -> DetailColumns:
        """Columns from (N, m) arrays (or nested sequences) with the EKF's status code per
        sensor (``USED``...) in place of the three masks; ``full`` (N,) default all True."""
        st = np.asarray(status)
        lu = np.asarray(loop_us, dtype=float)
        return cls(full=np.ones(len(lu), dtype=bool) if full is None else np.asarray(full, dtype=bool),
                   counts=np.asarray(counts, dtype=np.int64),
                   gain_idx=np.asarray(gain_idx, dtype=np.int64),
                   signal=np.asarray(signal, dtype=float), h_pred=np.asarray(h_pred, dtype=float),
                   innovation=np.asarray(innovation, dtype=float), used=st == USED,
                   out_of_model=st == OUT_OF_MODEL, gated=st == GATED,
                   loop_us=lu)



@dataclass(frozen=True, eq=False)
class Batch:
    """Everything one drain of the sink's queue produced, as columns (board time in µs)."""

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


def _cat(parts: list[Any]) -> Any:
    return np.concatenate(parts) if parts else None


def merge(batches: list[Batch]) -> Batch:
    """One batch from consecutive ones (fewer, larger ``send_columns`` in the logger process).

    Step details are kept only if every estimate-carrying batch has them.
    """
    if len(batches) == 1:
        return batches[0]
    with_est = [b for b in batches if b.est is not None]
    est = det = None
    if with_est:
        e = [b.est for b in with_est]
        est = EstimateColumns(**{f: None if any(getattr(x, f) is None for x in e)
                                 else np.concatenate([getattr(x, f) for x in e])
                                 for f in EstimateColumns.__dataclass_fields__})
        if all(b.det is not None for b in with_est):
            d = [b.det for b in with_est]
            det = DetailColumns(**{f: np.concatenate([getattr(x, f) for x in d])
                                   for f in DetailColumns.__dataclass_fields__})
    tt = [b.truth_t_us for b in batches if b.truth_t_us is not None]
    tx = [b.truth_x for b in batches if b.truth_x is not None]
    return Batch(est=est, det=det, truth_t_us=_cat(tt), truth_x=_cat(tx),
                 ev_t_us=[t for b in batches for t in b.ev_t_us],
                 ev_level=[lv for b in batches for lv in b.ev_level],
                 ev_text=[tx_ for b in batches for tx_ in b.ev_text])


# -- packed rows: the live sink's hot path ------------------------------------------------------
# The sink's hooks pack each estimate (and its step detail) into one fixed-size little-endian row
# of a preallocated buffer (``struct.Struct.pack_into``); whole blocks of rows go to the logger
# process as bytes, which reads them back as columns with ``np.frombuffer`` (no per-row Python).

TRUTH_FORMAT = "<q5d"
#: The truth's time series are written at this rate at most (the gripper view at its own).
TRUTH_RATE_HZ = 200.0
TRUTH_PERIOD_US = round(1e6 / TRUTH_RATE_HZ)


#: An estimate row is the estimate's controller-stream datagram (:data:`psn_daemon.client.DATAGRAM`,
#: the same bytes the controller gets) followed, with detail, by :func:`detail_format`'s part.
ROW_DETAIL_OFFSET = DATAGRAM.size


def detail_format(m: int) -> str:
    """``struct`` format of a row's detail part (m sensors), at :data:`ROW_DETAIL_OFFSET`:
    has-detail flag, loop time, then counts, gains, signal, h(x), innovation, status."""
    return f"<?d{m}q{m}q{m}d{m}d{m}d{m}b"


def row_size(m: int, detail: bool) -> int:
    """Bytes of one estimate row."""
    return DATAGRAM.size + (struct.calcsize(detail_format(m)) if detail else 0)


def row_dtype(m: int, detail: bool) -> np.dtype[Any]:
    """The numpy view of a row (same bytes, packed)."""
    fields: list[Any] = list(DATAGRAM_DTYPE.descr)
    if detail:
        fields += [("has_detail", "?"), ("loop_us", "<f8"), ("counts", "<i8", (m,)),
                   ("gain_idx", "<i8", (m,)), ("signal", "<f8", (m,)), ("h_pred", "<f8", (m,)),
                   ("innovation", "<f8", (m,)), ("status", "i1", (m,))]
    return np.dtype(fields)


#: the detail fields of a row, in :meth:`DetailColumns.from_status` order
_DETAIL_FIELDS = ("counts", "gain_idx", "signal", "h_pred", "innovation", "status", "loop_us")
TRUTH_DTYPE = np.dtype([("t_us", "<i8"), ("x", "<f8", (5,))])


def decode_rows(m: int, detail: bool, est: bytes, truth: bytes, ev_t_us: list[int],
                ev_level: list[str], ev_text: list[str]) -> Batch:
    """A :class:`Batch` from packed estimate and truth rows (and the events as lists)."""
    cols = dcols = None
    if est:
        a = np.frombuffer(est, dtype=row_dtype(m, detail))
        n = len(a)
        cols = EstimateColumns(t_us=a["t_board_us"].astype(np.int64), x=a["x"].copy(),
                               P=a["P"].reshape(n, 5, 5).copy(), nis=a["nis"].copy(),
                               n_used=a["n_used"].astype(np.int64),
                               health=a["health"].astype(np.int64),
                               flags=a["flags"].astype(np.int64),
                               track=a["track"].astype(np.int64))
        if detail:
            dcols = DetailColumns.from_status(*(a[f].copy() for f in _DETAIL_FIELDS),
                                              full=a["has_detail"].copy())
    tt = tx = None
    if truth:
        b = np.frombuffer(truth, dtype=TRUTH_DTYPE)
        tt, tx = b["t_us"].copy(), b["x"].copy()
    return Batch(est=cols, det=dcols, truth_t_us=tt, truth_x=tx, ev_t_us=list(ev_t_us),
                 ev_level=list(ev_level), ev_text=list(ev_text))
