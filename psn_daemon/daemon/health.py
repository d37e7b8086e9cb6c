"""Overall health, in the manner of robot_localization's diagnostics: OK, WARN, ERROR, STALE.

Evaluated about ten times a second by the loop (never per frame) from the link state and
counter differences over a sliding window of ``window_s``, and at once when a sample arrives
while the health says STALE (so the first estimates after a start, a reconnect or a stall carry
the right health, not the STALE of the silence before them). The first matching rule wins:

STALE
    the port is gone or being reopened, or no SAMPLES arrived for more than
    ``board.stale_periods`` sample periods (default 50, i.e. 50 ms at 1 kHz).
ERROR
    the last handshake failed (no INFO/ACK in time, or START refused), or the filter diverged
    (non-finite state, re-initialised) within the window.
WARN
    within the window: the NIS average is outside ``[nis_lo, nis_hi]`` times its expected value
    (the mean number of sensors used; NIS is chi² with that many degrees of freedom); more than
    ``frame_error_rate`` of the frames had CRC/COBS/format errors or were lost; more than
    ``out_of_model_rate`` of the sensor-steps were out of the model's domain or gated; the board
    reported overruns or transmit drops; a channel saturated; or the board rebooted (its
    sequence or clock restarted), which keeps the health at WARN for ``window_s`` after the
    reboot.
OK
    otherwise.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

from psn_daemon.daemon.pipeline import PipelineCounters
from psn_daemon.messages import Health

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HealthThresholds:
    """Limits of the WARN rules (see the module docstring).

    :param window_s: length of the sliding window, s.
    :param nis_lo, nis_hi: band of ``nis_avg / dof_avg`` (dimensionless).
    :param min_estimates: estimates since the last re-init before the NIS rule applies (the
        average itself starts after the pipeline's burn-in of 500).
    :param frame_error_rate: fraction of frames damaged or lost.
    :param out_of_model_rate: fraction of sensor-steps out of model or gated.
    """

    window_s: float = 5.0
    nis_lo: float = 0.2
    nis_hi: float = 5.0
    min_estimates: int = 1000
    frame_error_rate: float = 0.01
    out_of_model_rate: float = 0.25


@dataclass(frozen=True)
class _Snap:
    t_s: float
    frames: int
    samples: int
    bad: int
    lost: int
    oom: int
    diverged: int
    saturated: int
    board_errs: int
    reboots: int


class HealthMonitor:
    """Computes :class:`Health` and the reasons for it.

    :param n_sensors: sensors per sweep (for the out-of-model rate).
    :param stale_after_s: silence after which the health is STALE, s.
    """

    def __init__(self, n_sensors: int, stale_after_s: float,
                 thresholds: HealthThresholds | None = None) -> None:
        self.m = n_sensors
        self.stale_after_s = stale_after_s
        self.th = thresholds or HealthThresholds()
        self._snaps: deque[_Snap] = deque()
        self._last_samples = -1
        self._last_sample_t: float | None = None
        self.health = Health.STALE
        self.reasons: tuple[str, ...] = ("starting",)

    def note_samples(self, t_s: float, samples: int) -> None:
        """Record the SAMPLES count at time ``t_s`` (monotonic s)."""
        if samples != self._last_samples:
            self._last_samples = samples
            self._last_sample_t = t_s

    def silent_for(self, t_s: float) -> float:
        """Seconds since the SAMPLES count last changed (inf if never)."""
        return math.inf if self._last_sample_t is None else t_s - self._last_sample_t

    def forget_silence(self, t_s: float) -> None:
        """Restart the silence clock (after a reconnect)."""
        self._last_sample_t = t_s

    def evaluate(self, t_s: float, link_state: str, handshake_error: str | None,
                 c: PipelineCounters, board_errors: int = 0,
                 estimates_since_reinit: int = 0) -> Health:
        """Update and return :attr:`health`; :attr:`reasons` says why.

        :param t_s: monotonic time, s.
        :param link_state: ``streaming`` when the link is up and started; anything else
            (``connecting``, ``handshake``, ``down``) counts as no data.
        :param handshake_error: the last handshake's failure, or None.
        :param board_errors: the board's STATUS overruns + dropped_tx.
        """
        self.note_samples(t_s, c.samples)
        snap = _Snap(t_s, c.frames, c.samples, c.frame_errors, c.lost_frames,
                     c.out_of_model + c.gated, c.diverged, c.saturated, board_errors, c.reboots)
        snaps = self._snaps
        snaps.append(snap)
        while len(snaps) > 2 and snaps[1].t_s <= t_s - self.th.window_s:
            snaps.popleft()
        old = snaps[0]
        reasons: list[str] = []
        health = Health.OK
        silent = self.silent_for(t_s)
        if link_state != "streaming":
            if handshake_error is not None:
                health, reasons = Health.ERROR, [f"handshake failed: {handshake_error}"]
            else:
                health, reasons = Health.STALE, [f"link {link_state}"]
        elif silent > self.stale_after_s:
            health, reasons = Health.STALE, [f"no samples for {silent:.2f} s"]
        if health == Health.OK and snap.diverged > old.diverged:
            health, reasons = Health.ERROR, ["filter diverged (re-initialised)"]
        if health == Health.OK:
            th = self.th
            n_frames = snap.frames - old.frames
            n_bad = (snap.bad - old.bad) + (snap.lost - old.lost)
            if n_frames + n_bad > 0 and n_bad / (n_frames + n_bad) > th.frame_error_rate:
                reasons.append(f"{n_bad} of {n_frames + n_bad} frames damaged or lost "
                               f"in {th.window_s:g} s")
            n_steps = (snap.samples - old.samples) * self.m
            if n_steps and (snap.oom - old.oom) / n_steps > th.out_of_model_rate:
                reasons.append(f"{100 * (snap.oom - old.oom) / n_steps:.0f} % of sensor steps "
                               f"out of model or gated")
            if estimates_since_reinit >= th.min_estimates and c.dof_avg > 0 \
                    and math.isfinite(c.nis_avg):
                ratio = c.nis_avg / c.dof_avg
                if not th.nis_lo <= ratio <= th.nis_hi:
                    reasons.append(f"NIS average {c.nis_avg:.2f} vs expected {c.dof_avg:.2f}")
            if snap.board_errs > old.board_errs:
                reasons.append(f"board overruns/drops +{snap.board_errs - old.board_errs}")
            if snap.saturated > old.saturated:
                reasons.append(f"{snap.saturated - old.saturated} saturated sweeps")
            if snap.reboots > old.reboots:
                n = snap.reboots - old.reboots
                reasons.append(f"board rebooted{f' {n} times' if n > 1 else ''} "
                               f"in the last {th.window_s:g} s")
            if reasons:
                health = Health.WARN
        self.health = health
        self.reasons = tuple(reasons)
        return health
