"""One SAMPLES frame through conversion and the supervisor into an :class:`Estimate`.

The frame's counts become mV by the board's :class:`~psn_daemon.daemon.convert.Converter`. The
supervisor (:mod:`psn_daemon.estimation.supervisor`; with ``object.candidates``, the bank of
:mod:`psn_daemon.estimation.bank`, one supervisor per candidate model) decides whether an
object is there, starts and monitors the EKFs of eqs. (3)-(5), and says what to publish;
acquisition, loss, re-acquisition, divergence and the running NIS average are its own. This module turns its
answer into the :class:`~psn_daemon.messages.Estimate`, the flags and the counters, and each of
its transitions into an event. The pipeline asks for a restart (the supervisor drops its tracks
and the data acquire the object again); new filters flag the estimate ``REINIT``
(``counters.reinits``).

A step's per-sensor :class:`~psn_daemon.sinks.base.StepDetail` is built here
(:meth:`Estimator.detail`: the frame's raw counts and gains and its calibrated signals, with the
filter's h(x̂), innovation and status), and a new filter tuning is taken without losing the
state (:meth:`Estimator.set_filter_config`). No I/O, no maths of its own.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from firmware_protocol.messages import Samples
from psn_daemon.config.types import PsnConfig
from psn_daemon.daemon.convert import Converter
from psn_daemon.daemon.counters import PipelineCounters
from psn_daemon.daemon.fanout import SinkFanout
from psn_daemon.errors import ConfigError
from psn_daemon.estimation.bank import make_supervisor, recognise
from psn_daemon.estimation.ekf import MISSING
from psn_daemon.messages import Estimate, EstimateFlag, Health, TrackState
from psn_daemon.sinks.base import StepDetail


class Estimator:
    """The conversion, the supervisor and their bookkeeping for one pipeline.

    :param cfg: the config (sensors, filter, ``supervisor:`` section).
    :param counters: the pipeline's counters, bumped here per sample.
    :param fanout: where transitions are published as events, and whose detail sinks and
        schedule decide when a step's detail is built.
    """

    def __init__(self, cfg: PsnConfig, counters: PipelineCounters, fanout: SinkFanout) -> None:
        #: the supervisor of the pinned model, or the recognition bank over the config's
        #: object.candidates (psn_daemon.estimation.bank)
        self.sup = make_supervisor(cfg)
        self.counters = counters
        self.fanout = fanout
        self._restart: str | None = None
        self.m = len(cfg.sensors)
        #: counts to mV for the board's INFO (None before one: no frame can be stepped)
        self.converter: Converter | None = None
        #: the calibrated signals (mV, sensor order) of the last frame stepped
        self.signal: list[float] = []

    @property
    def cfg(self) -> PsnConfig:
        return self.sup.cfg

    def restart(self, reason: str) -> None:
        """Drop every track at the next sample (new board INFO, reboot, gap, reconnect)."""
        self._restart = reason

    def set_filter_config(self, cfg: PsnConfig) -> None:
        """Swap the filter tuning, the supervisor's thresholds and the sensor model (SIGHUP)
        without losing the state: ``cfg.filter``, ``cfg.object``, the ``supervisor:`` section
        and each sensor's pose, eq. (1) calibration and noise are taken (the board section and
        the sinks stay as they are); every running filter continues from its x, P and time.

        :raises ConfigError: ``cfg`` has other sensors (names or order) than the running
            config: the channel mapping and the board's START depend on them.
        """
        old = self.cfg
        if cfg.sensor_names != old.sensor_names:
            raise ConfigError(f"the sensors changed (from {', '.join(old.sensor_names)} to "
                              f"{', '.join(cfg.sensor_names)}); that needs a restart",
                              key="sensors")
        sections = dict(old.sections)
        if "supervisor" in cfg.sections:
            sections["supervisor"] = cfg.sections["supervisor"]
        self.sup.reconfigure(dataclasses.replace(
            old, filter=cfg.filter, object=cfg.object, sensors=cfg.sensors, text=cfg.text,
            sections=sections))

    def step(self, seq: int, s: Samples, t_us: int, t_host_ns: int, flags: EstimateFlag,
             health: Health, health_check: Callable[[], Health] | None = None) -> Estimate:
        """Convert frame ``s`` (number ``seq``, received at ``t_host_ns``) to mV and step the
        supervisor with it at board time ``t_us`` (µs); the estimate is numbered
        ``counters.estimates``. Needs :attr:`converter`.

        :param flags: the pipeline's flags for this frame (``SEQ_GAP``); a saturated or
            overloaded channel adds ``SATURATED`` (``counters.saturated``).
        :param health: the health to stamp; ``health_check`` (if given) is asked instead when
            that says STALE (samples flow again) or the estimate re-initialises, so the live
            loop's monitor answers at once rather than at its next tick.
        """
        sup, c = self.sup, self.counters
        assert self.converter is not None
        sig, saturated = self.converter.signals(s)
        self.signal = sig
        if saturated:
            flags |= EstimateFlag.SATURATED
            c.saturated += 1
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
        nis, n_used, flags = self._track_outcome(flags)
        if health_check is not None and (health is Health.STALE or flags & EstimateFlag.REINIT):
            health = health_check()
        x, P, rec = recognise(sup)
        est = Estimate(seq=seq, t_board_us=t_us, t_host_ns=t_host_ns, x=x, P=P, nis=nis,
                       n_used=n_used, health=health, flags=flags, index=c.estimates,
                       track=state, track_age_s=sup.time_in_state(), object_class=rec.cls,
                       object_p=rec.probability, size=rec.size, size_sigma=rec.size_sigma)
        c.estimates += 1
        return est

    def _track_outcome(self, flags: EstimateFlag) -> tuple[float, int, EstimateFlag]:
        """NIS, sensors used and flags of the published track's update (counted)."""
        c = self.counters
        trk = self.sup.track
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
        return nis, n_used, flags

    def detail(self, s: Samples, loop_us: float = math.nan) -> StepDetail:
        """The per-sensor detail of frame ``s``, the last one :meth:`step` took, in sensor order:
        its raw counts and gain indices, its calibrated signals (mV), and the filter's h(x̂)
        and innovation (mV) and status from the track that ran at it (NaN and ``MISSING`` when
        none did).

        :param loop_us: the longest loop time since the previous detail, µs (NaN: unknown).
        """
        assert self.converter is not None
        counts, gains = self.converter.raw(s)
        trk = self.sup.track
        if trk is None:
            h_pred, nu, status = [math.nan] * self.m, [math.nan] * self.m, [MISSING] * self.m
        else:
            h_pred, nu, status = trk.ekf.detail_lists()
        return StepDetail(counts=counts, gain_idx=gains, signal=self.signal, h_pred=h_pred,
                          innovation=nu, status=status, loop_us=loop_us)

    def detail_due(self, s: Samples, est: Estimate,
                   loop_us: Callable[[], float]) -> Callable[[], StepDetail] | None:
        """A builder of :meth:`detail` for frame ``s`` (just stepped, giving ``est``) when the
        fanout's detail sinks are due one (:class:`~psn_daemon.sinks.base.DetailSchedule`: their
        rate, a notable step, a gain switch), else None. ``loop_us`` is asked when it is built."""
        fo = self.fanout
        if not fo.detail_sinks:
            return None
        assert self.converter is not None
        if not fo.schedule.due(est.t_board_us, int(est.flags), self.converter.raw(s)[1]):
            return None
        return lambda: self.detail(s, loop_us())

    def estimates_since_lock(self) -> int:
        """Samples since the current lock (0 unless TRACKING)."""
        return self.sup.tracked if self.sup.state == TrackState.TRACKING else 0
