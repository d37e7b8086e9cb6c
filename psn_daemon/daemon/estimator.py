"""One SAMPLES frame's calibrated signals through the supervisor into an estimate's numbers.

The supervisor (:mod:`psn_daemon.estimation.supervisor`) decides whether an object is there,
starts and monitors the EKFs of eqs. (3)-(5), and says what to publish; this module turns its
answer into the :class:`~psn_daemon.messages.Estimate` fields, the flags and the counters, and
its transitions into events. No I/O, no maths of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.counters import PipelineCounters
from psn_daemon.daemon.fanout import SinkFanout
from psn_daemon.estimation.ekf import MISSING
from psn_daemon.estimation.supervisor import Supervisor
from psn_daemon.messages import EstimateFlag, TrackState

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class StepNumbers:
    """What one sample gives an estimate: state, covariance, NIS, sensors used, flags, track."""

    x: FloatArray
    P: FloatArray
    nis: float
    n_used: int
    flags: EstimateFlag
    track: TrackState
    track_age_s: float


class Estimator:
    """The supervisor and its bookkeeping for one pipeline.

    :param cfg: the config (sensors, filter, ``supervisor:`` section).
    :param counters: the pipeline's counters, bumped here per sample.
    :param fanout: where transitions are published as events.
    """

    def __init__(self, cfg: PsnConfig, counters: PipelineCounters, fanout: SinkFanout) -> None:
        self.sup = Supervisor(cfg)
        self.counters = counters
        self.fanout = fanout
        self._restart: str | None = None
        self.m = len(cfg.sensors)

    @property
    def cfg(self) -> PsnConfig:
        return self.sup.cfg

    def restart(self, reason: str) -> None:
        """Drop every track at the next sample (new board INFO, reboot, gap, reconnect)."""
        self._restart = reason

    def reconfigure(self, cfg: PsnConfig) -> None:
        self.sup.reconfigure(cfg)

    def step(self, t_us: int, sig: FloatArray, flags: EstimateFlag) -> StepNumbers:
        """Step the supervisor at board time ``t_us`` (µs) with signals ``sig`` (mV)."""
        sup, c = self.sup, self.counters
        t = t_us * 1e-6
        if self._restart is not None:
            sup.restart(t, self._restart)
            self.fanout.event("INFO", f"supervisor restarted: {self._restart}", t_us)
            self._restart = None
        n_acq = sup.acquisitions
        state = sup.step(t, sig)
        if sup.acquisitions != n_acq:   # new filters started at this sample
            c.reinits += 1
            flags |= EstimateFlag.REINIT
        if sup.events:
            for tr in sup.events:
                self.fanout.event(tr.level, f"track {tr.old.name} -> {tr.new.name}: {tr.reason}",
                                  t_us)
            sup.events.clear()
        c.reacquisitions = sup.reacquisitions
        c.diverged = sup.diverged
        c.nis_avg, c.dof_avg = sup.nis_avg, sup.dof_avg
        x, P = sup.published()
        trk = sup.track
        if trk is None:
            nis, n_used = math.nan, 0
        else:
            o = trk.out
            nis, n_used = o.nis, o.n_used
            if o.rejected:
                c.rejected += 1
            if o.n_out_of_model:
                flags |= EstimateFlag.OUT_OF_MODEL
                c.out_of_model += o.n_out_of_model
            if o.n_gated:
                flags |= EstimateFlag.GATED
                c.gated += o.n_gated
        if n_used == 0:
            flags |= EstimateFlag.NO_UPDATE
            c.no_update += 1
        return StepNumbers(x=x, P=P, nis=nis, n_used=n_used, flags=flags, track=state,
                           track_age_s=sup.time_in_state())

    def detail_lists(self) -> tuple[list[float], list[float], list[int]]:
        """The stepped filter's per-sensor h, innovation and status (NaN and MISSING when no
        filter ran at this sample)."""
        trk = self.sup.track
        if trk is None:
            nan = [math.nan] * self.m
            return nan, list(nan), [MISSING] * self.m
        return trk.ekf.detail_lists()

    def estimates_since_lock(self) -> int:
        """Samples since the current lock (0 unless TRACKING)."""
        return self.sup.tracked if self.sup.state == TrackState.TRACKING else 0
