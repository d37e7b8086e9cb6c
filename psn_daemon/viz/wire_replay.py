"""The live rerun view's per-sensor detail and truth, rebuilt off the loop from the wire frames.

The live loop hands the rerun logger process only what it has anyway (docs/live-view.md § How
it stays off the real-time loop): every raw wire segment it received (``on_raw``) and
every estimate's controller datagram, in order. :class:`WireReplay` runs in the logger process
and turns them back into the rows :func:`psn_daemon.viz.batch.decode_rows` reads: each
estimate's datagram followed by its step detail, and the truth rows.

Why this is exact: the loop's estimates are a deterministic function of the wire frames (the
pipeline, its supervisor and filters: :mod:`psn_daemon.daemon.pipeline`), so this module runs
the same pipeline over the same raw segments, with a detail sink at the loop's own rule
(:class:`~psn_daemon.sinks.base.DetailSchedule`), and takes each step's detail from it. The
detail is kept only where its estimate is the loop's bit for bit (the datagram's x and P), so
a row the two disagree on (a segment dropped while the logger lagged, a reconnect the logger
did not see) shows no detail rather than a wrong one; such rows are counted in
:attr:`WireReplay.unverified`.

The loop-time plot shows each estimate's latency from its receive to its controller datagram
(``t_send_ns - t_host_ns`` of the datagram), the maximum since the previous detail so that a
spike is never skipped. No I/O here: records in, rows out.
"""

from __future__ import annotations

import logging
import math
import struct

import numpy as np

from firmware_protocol.clock import BoardClock
from psn_daemon.client import DATAGRAM, FLOATS_OFFSET, HEADER, N_FLOATS
from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.pipeline import Pipeline
from psn_daemon.errors import PsnError
from psn_daemon.messages import Estimate
from psn_daemon.sinks.base import Sink, StepDetail
from psn_daemon.viz.batch import TRUTH_FORMAT, TRUTH_PERIOD_US, detail_format

log = logging.getLogger(__name__)

_FLOATS = struct.Struct(f"<{N_FLOATS}d")
#: estimates of the replaying pipeline kept while waiting for the loop's (a few seconds)
_MAX_PENDING = 8192


class _Steps(Sink):
    """The replaying pipeline's estimates with their details, and its truth, in order."""

    name = "wire-replay"
    wants_truth = True

    def __init__(self, detail_rate_hz: float | None) -> None:
        self.wants_detail = True
        self.detail_rate_hz = detail_rate_hz
        self.steps: dict[int, tuple[Estimate, StepDetail | None]] = {}
        self.truth: list[tuple[int, np.ndarray]] = []

    def on_estimate(self, est: Estimate, detail: StepDetail | None = None) -> None:
        steps = self.steps
        steps[est.seq] = (est, detail)
        if len(steps) > _MAX_PENDING:
            del steps[next(iter(steps))]

    def on_truth(self, t_board_us: int, x_true: np.ndarray) -> None:
        self.truth.append((t_board_us, x_true))


class WireReplay:
    """Records in (raw wire segments, datagrams, a reloaded config), rows out (:attr:`est`,
    :attr:`truth`, bytes in the formats of :mod:`psn_daemon.viz.batch`).

    :param cfg: the daemon's config (sensors, filter, supervisor, ``board:``).
    :param detail: rebuild the per-sensor detail (``rerun.detail``); False: rows carry none.
    :param detail_rate_hz: its rate, Hz of board time (and every notable step); None: every step.
    :param geometry_rate_hz: the gripper view's redraw rate: truth rows are kept at the first
        of each truth-series period and of each redraw, as the writer draws them.
    """

    def __init__(self, cfg: PsnConfig, *, detail: bool, detail_rate_hz: float | None,
                 geometry_rate_hz: float) -> None:
        self.m = m = len(cfg.sensors)
        self.detail = detail
        self.est = bytearray()
        self.truth = bytearray()
        #: rows that were due a detail but got none: their estimate was not reproduced
        self.unverified = 0
        self._steps = _Steps(detail_rate_hz)
        self._pipe = Pipeline(cfg, sinks=[self._steps])
        #: the board clock, anchored at each estimate's board time (the loop's at its SAMPLES)
        self._clock = BoardClock()
        self._lat_max_us = math.nan
        self._pack = struct.Struct(detail_format(m)).pack
        self._no_detail = self._pack(False, math.nan, *([0] * (2 * m)), *([math.nan] * (3 * m)),
                                     *([0] * m))
        self._truth_row = struct.Struct(TRUTH_FORMAT).pack
        self._geom_period_us = max(1, round(1e6 / geometry_rate_hz))
        self._last_truth_kk: tuple[int, int] | None = None
        self._warned = False

    # -- records ------------------------------------------------------------------------------

    def raw(self, wire: bytes) -> None:
        """One wire segment as the loop received it (good or not), through a pipeline like the
        loop's: its estimates wait for the loop's datagrams; SIM_TRUTH becomes truth rows."""
        try:
            self._pipe.feed(wire, 0)
        except PsnError as exc:       # a board the loop refuses too; nothing more to show
            if not self._warned:
                self._warned = True
                log.warning("rerun: the wire does not replay (%s); no per-sensor detail", exc)
        for t_us, x in self._steps.truth:
            self._add_truth(t_us, x)
        self._steps.truth.clear()

    def estimate(self, datagram: bytes) -> None:
        """One estimate's controller datagram: appends its row (datagram, then its detail)."""
        if len(datagram) != DATAGRAM.size:
            raise ValueError(f"estimate record of {len(datagram)} bytes, expected {DATAGRAM.size}")
        _, _, _, seq, _, _, _, t_us, t_host, t_send = HEADER.unpack_from(datagram, 0)
        self.est += datagram
        self._clock.anchor(t_us)
        if not self.detail:
            return
        if t_send and t_host and t_send >= t_host:
            lat = (t_send - t_host) * 1e-3
            if not lat <= self._lat_max_us:          # (NaN: the first since the last detail)
                self._lat_max_us = lat
        step = self._steps.steps.pop(seq, None)
        if step is None or step[1] is None:
            if step is None or step[0].t_board_us != t_us:
                self.unverified += 1
                self._unverified_log(seq)
            self.est += self._no_detail
            return
        est, d = step
        post = _FLOATS.unpack_from(datagram, FLOATS_OFFSET)
        if (est.t_board_us != t_us or est.x.tobytes() != np.array(post[0:5]).tobytes()
                or est.P.tobytes() != np.array(post[5:30]).tobytes()):
            self.unverified += 1
            self._unverified_log(seq)
            self.est += self._no_detail
            return
        lat, self._lat_max_us = self._lat_max_us, math.nan
        self.est += self._pack(True, lat, *d.counts, *d.gain_idx, *d.signal, *d.h_pred,
                               *d.innovation, *d.status)

    def reconfig(self, new: PsnConfig) -> None:
        """The loop reloaded its config (SIGHUP): take the same, as
        :meth:`psn_daemon.daemon.pipeline.Pipeline.set_filter_config` does."""
        try:
            self._pipe.set_filter_config(new)
        except PsnError as exc:
            log.warning("rerun: the reloaded config does not replay (%s)", exc)

    def take(self) -> tuple[bytes, bytes]:
        """The estimate and truth rows made since the last call."""
        est, truth = bytes(self.est), bytes(self.truth)
        self.est.clear()
        self.truth.clear()
        return est, truth

    def _unverified_log(self, seq: int) -> None:
        if not self._warned:
            self._warned = True
            log.warning("rerun: the estimate of seq %d could not be reproduced from the wire (a "
                        "segment lost before it?); its detail is left out (further ones are "
                        "counted)", seq)

    # -- truth --------------------------------------------------------------------------------

    def _add_truth(self, t: int, x: np.ndarray) -> None:
        """A truth row at the pipeline's unwrapped board time (the loop's, for the same wire)."""
        kk = (t // TRUTH_PERIOD_US, t // self._geom_period_us)
        if kk == self._last_truth_kk:
            return
        self._last_truth_kk = kk
        q1, v1, q2, v2, lam = x.tolist()
        self.truth += self._truth_row(t, q1, v1, q2, v2, lam)
