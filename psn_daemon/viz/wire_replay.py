"""The live rerun view's per-sensor detail and truth, rebuilt off the loop from the wire frames.

The live loop hands the rerun logger process only what it has anyway (docs/live-view.md § How
it stays off the real-time loop): every raw wire segment it received (``on_raw``) and
every estimate's controller datagram, in order. :class:`WireReplay` runs in the logger process
and turns them back into the rows :func:`psn_daemon.viz.batch.decode_rows` reads: each
estimate's datagram followed by its step detail, and the truth rows.

Why this is exact: the filter's state between two steps is the previous estimate (x, P at
t_{k-1}, both in its datagram), so step k's detail is a function of that posterior, the board
time t_k and the SAMPLES frame k. At the steps that get a detail (:class:`DetailSchedule`, the
loop's own rule) this module converts the frame's counts to mV with the board's INFO
(:mod:`psn_daemon.daemon.convert`), and runs the EKF (eqs. (3)-(5), :mod:`.fast_ekf`) from that
posterior over tau = t_k - t_{k-1}: the prediction h(x) at the prior, the innovation y - h and
each sensor's status are then the loop's. The detail is kept only where the step reproduces
the loop's posterior bit for bit (the datagram's x and P), so a row whose predecessor never
arrived (dropped while the logger lagged, or not published because the filter diverged)
shows no detail rather than a wrong one; such rows are counted in :attr:`WireReplay.unverified`.

The loop-time plot shows each estimate's latency from its receive to its controller datagram
(``t_send_ns - t_host_ns`` of the datagram), the maximum since the previous detail so that a
spike is never skipped. No I/O here: records in, rows out.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import struct

import numpy as np

from firmware_protocol import ProtocolVersionError, StreamDecoder
from firmware_protocol.clock import BoardClock
from firmware_protocol.framing import Frame
from firmware_protocol.messages import Info, Samples, SimTruth
from psn_daemon.client import DATAGRAM, FLOATS_OFFSET, HEADER, N_FLOATS
from psn_daemon.config.board import board_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.convert import Converter, sensor_channels
from psn_daemon.errors import PsnError
from psn_daemon.estimation.ekf import StepOut
from psn_daemon.estimation.fast_ekf import FastEkf
from psn_daemon.messages import EstimateFlag
from psn_daemon.sinks.base import DetailSchedule
from psn_daemon.viz.batch import TRUTH_FORMAT, TRUTH_PERIOD_US, detail_format

log = logging.getLogger(__name__)

_REINIT = int(EstimateFlag.REINIT)
_FLOATS = struct.Struct(f"<{N_FLOATS}d")
#: the datagram's board time: after magic, version, size, seq, flags, health, n_used
_T_US = struct.Struct("<Q")
_T_OFFSET = struct.calcsize("<4sHHIHBB")


class WireReplay:
    """Records in (raw wire segments, datagrams, a reloaded tuning), rows out (:attr:`est`,
    :attr:`truth`, bytes in the formats of :mod:`psn_daemon.viz.batch`).

    :param cfg: the daemon's config (sensors, filter, ``board:``).
    :param detail: rebuild the per-sensor detail (``rerun.detail``); False: rows carry none.
    :param detail_rate_hz: its rate, Hz of board time (and every notable step); None: every step.
    :param geometry_rate_hz: the gripper view's redraw rate: truth rows are kept at the first
        of each truth-series period and of each redraw, as the writer draws them.
    """

    def __init__(self, cfg: PsnConfig, *, detail: bool, detail_rate_hz: float | None,
                 geometry_rate_hz: float) -> None:
        self.cfg = cfg
        self.m = m = len(cfg.sensors)
        self.detail = detail
        self.est = bytearray()
        self.truth = bytearray()
        #: rows that were due a detail but got none: their step could not be reproduced (no
        #: SAMPLES frame with their seq, no INFO yet, or a posterior that differs)
        self.unverified = 0
        self._channels = sensor_channels(cfg, board_config(cfg))
        self._decoder = StreamDecoder(raise_on_version_mismatch=False)
        self._conv: Converter | None = None
        self._ekf = FastEkf(cfg)
        self._out = StepOut(m)
        self._schedule = DetailSchedule(detail_rate_hz)
        self._samples: tuple[int, Samples] | None = None
        self._sig: list[float] = []
        #: the previous estimate's datagram (its board time, x and P: the filter's state)
        self._prev: bytes | None = None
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
        """One wire segment as the loop received it (good or not): INFO configures the
        conversion, SAMPLES waits for its estimate, SIM_TRUTH becomes a truth row. The same
        stream decoder as the loop's: it salvages, and drops duplicates and out-of-order frames,
        exactly as the loop's does."""
        try:
            frames = self._decoder.feed(wire)
        except ProtocolVersionError:       # the loop refuses such a board; nothing to show
            return
        for fr in frames:
            self._frame(fr)

    def _frame(self, fr: Frame) -> None:
        msg = fr.msg
        if type(msg) is Samples:
            self._samples = (fr.seq, msg)
        elif type(msg) is SimTruth:
            self._add_truth(msg)
        elif type(msg) is Info:
            try:
                self._conv = Converter(msg, self._channels)
            except (PsnError, ValueError) as exc:
                log.warning("rerun: the board's INFO does not fit the config (%s); no "
                            "per-sensor detail until one does", exc)
                self._conv = None

    def estimate(self, datagram: bytes) -> None:
        """One estimate's controller datagram: appends its row (datagram, then its detail)."""
        if len(datagram) != DATAGRAM.size:
            raise ValueError(f"estimate record of {len(datagram)} bytes, expected {DATAGRAM.size}")
        _, _, _, seq, flags, _, _, t_us, t_host, t_send = HEADER.unpack_from(datagram, 0)
        self.est += datagram
        prev, self._prev = self._prev, datagram       # unpacked only where a detail is due
        self._clock.anchor(t_us)
        if not self.detail:
            return
        if t_send and t_host and t_send >= t_host:
            lat = (t_send - t_host) * 1e-3
            if not lat <= self._lat_max_us:          # (NaN: the first since the last detail)
                self._lat_max_us = lat
        sm = self._samples
        conv = self._conv
        if sm is None or sm[0] != seq or conv is None:
            # No frame for it (a frame the loop decoded but this decoder did not): gains unknown.
            if self._schedule.due(t_us, flags, ()):
                self.unverified += 1
                self._unverified_log(seq)
            self.est += self._no_detail
            return
        s = sm[1]
        counts, gains = conv.raw(s)
        if not self._schedule.due(t_us, flags, gains):
            self.est += self._no_detail
            return
        detail = self._step(s, conv, t_us, flags, prev, datagram)
        if detail is None:
            self.unverified += 1
            self._unverified_log(seq)
            self.est += self._no_detail
            return
        h, nu, status = detail
        lat, self._lat_max_us = self._lat_max_us, math.nan
        self.est += self._pack(True, lat, *counts, *gains, *self._sig, *h, *nu, *status)

    def reconfig(self, new: PsnConfig) -> None:
        """The loop swapped its filter tuning (SIGHUP): take the same (only ``filter``, as
        :meth:`psn_daemon.daemon.pipeline.Pipeline.set_filter_config` does)."""
        self.cfg = dataclasses.replace(self.cfg, filter=new.filter, text=new.text)
        self._ekf = FastEkf(self.cfg)

    def take(self) -> tuple[bytes, bytes]:
        """The estimate and truth rows made since the last call."""
        est, truth = bytes(self.est), bytes(self.truth)
        self.est.clear()
        self.truth.clear()
        return est, truth

    # -- the step -----------------------------------------------------------------------------

    def _step(self, s: Samples, conv: Converter, t_us: int, flags: int, prev: bytes | None,
              datagram: bytes) -> tuple[list[float], list[float], list[int]] | None:
        """The loop's step from the previous posterior (``prev``, the previous estimate's
        datagram); its (h, nu, status) when it reproduces this estimate's posterior exactly,
        else None."""
        ekf = self._ekf
        if flags & _REINIT:
            ekf.reset()                     # the loop restarted from x0, P0 here
        elif prev is None:
            return None
        else:
            pf = _FLOATS.unpack_from(prev, FLOATS_OFFSET)
            ekf.reset(x0=np.array(pf[0:5]), P0=np.array(pf[5:30]).reshape(5, 5))
            ekf.t = _T_US.unpack_from(prev, _T_OFFSET)[0] * 1e-6
        sig, _ = conv.signals(s)
        self._sig = sig
        o = self._out
        ekf.step_into(t_us * 1e-6, sig, o)
        post = _FLOATS.unpack_from(datagram, FLOATS_OFFSET)
        if o.x.tolist() != list(post[0:5]) or o.P.ravel().tolist() != list(post[5:30]):
            return None
        return ekf.detail_lists()

    def _unverified_log(self, seq: int) -> None:
        if not self._warned:
            self._warned = True
            log.warning("rerun: the step of estimate seq %d could not be reproduced from its "
                        "frame and the previous estimate (a row lost before it?); its detail is "
                        "left out (further ones are counted)", seq)

    # -- truth --------------------------------------------------------------------------------

    def _add_truth(self, msg: SimTruth) -> None:
        """A truth row on the board's unwrapped time: relative to the last estimate's (the loop
        unwraps SIM_TRUTH against the last SAMPLES time, which is the same instant mod 2**32)."""
        t = self._clock.at(msg.t_us)
        kk = (t // TRUTH_PERIOD_US, t // self._geom_period_us)
        if kk == self._last_truth_kk:
            return
        self._last_truth_kk = kk
        self.truth += self._truth_row(t, msg.q1, msg.q1_dot, msg.q2, msg.q2_dot, msg.lam)

