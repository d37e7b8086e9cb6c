"""Capture a calibration sweep through the daemon's board link (paper Sec. 2.2).

The daemon (:class:`~psn_daemon.daemon.runner.Daemon`: serial link, handshake, pipeline) reads
the board while a positioner moves the white cylinder over a grid. Here the positioner is the
simulated board's calibration-sweep scenario (a ``sweep:`` section, :mod:`psn_daemon.sim.sweep`),
which steps the cylinder on a grid and reports each position in SIM_TRUTH frames. A
:class:`CaptureSink` records every SAMPLES frame's signals (mV, converted by the pipeline from
counts, gain index and the board's INFO) and every SIM_TRUTH position (gripper frame G, mm).

:func:`align` then keeps each sample whose position is unambiguous: the SIM_TRUTH before it, at
it and after it report the same centre (so a multiplexed channel converted around a move of
the positioner is never attributed to the wrong grid point), and maps that centre into every
sensor's frame by ^Si T_G (Sec. 3). Samples are not averaged per grid point: the fit's residual
variance must be that of one sample, the EKF's R.

Units: board time µs, positions mm, signals mV.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from psn_daemon.calibration.sweep import SensorSweep, Sweep
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import CalibrationError, InputError
from psn_daemon.messages import Estimate, EstimateFlag
from psn_daemon.progress import progress
from psn_daemon.sinks.base import Sink, StepDetail

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Two SIM_TRUTH positions closer than this are the same grid point, mm.
SAME_POINT_MM = 1e-6


class CaptureSink(Sink):
    """Records signals per SAMPLES frame and positions per SIM_TRUTH (pipeline thread; the
    hooks only append to lists)."""

    name = "calibration-capture"
    wants_detail = True

    def __init__(self, duration_s: float = float("inf"),
                 on_done: Callable[[], None] | None = None) -> None:
        """:param duration_s: board time to record from the first sample, s; later frames (a
        board re-started after its scenario ended) are ignored and ``on_done`` is called."""
        self.duration_us = duration_s * 1e6
        self.on_done = on_done
        self.done = False
        self._t0: int | None = None
        self.t_samples: list[int] = []
        self.signals: list[FloatArray] = []
        self.saturated: list[bool] = []
        self.t_truth: list[int] = []
        self.q: list[tuple[float, float]] = []
        self.lock = threading.Lock()

    def on_estimate(self, est: Estimate, detail: StepDetail | None = None) -> None:
        if detail is None or self.done:
            return
        if self._t0 is None:
            self._t0 = int(est.t_board_us)
        if est.t_board_us - self._t0 >= self.duration_us:
            self.done = True
            if self.on_done is not None:
                self.on_done()
            return
        with self.lock:
            self.t_samples.append(int(est.t_board_us))
            self.signals.append(np.array(detail.signal, dtype=float))
            self.saturated.append(bool(est.flags & EstimateFlag.SATURATED))

    def on_truth(self, t_board_us: int, x_true: NDArray[np.float64]) -> None:
        if self.done:
            return
        with self.lock:
            self.t_truth.append(int(t_board_us))
            self.q.append((float(x_true[0]), float(x_true[2])))

    @property
    def n_samples(self) -> int:
        return len(self.t_samples)


@dataclass(frozen=True)
class CaptureStats:
    """How many samples were captured and kept (each kept sample gives one point per sensor)."""

    n_samples: int
    n_truth: int
    n_kept: int
    n_ambiguous: int        # no SIM_TRUTH on both sides, or the positioner moved around it


#: SIM_TRUTH frames to skip after each move of the positioner: auto-ranging may switch a
#: channel's gain once after a jump (the board's note in config/scenarios/calibration_sweep.yaml).
SETTLE_FRAMES = 3


def align(sink: CaptureSink, cfg: PsnConfig, source: str = "<capture>",
          settle_frames: int = SETTLE_FRAMES) -> tuple[Sweep, CaptureStats]:
    """Pair each sample with the positioner's centre and map it into each sensor's frame.

    A sample is kept when the SIM_TRUTH at or before it reports the same centre as the
    ``settle_frames`` before that and as the one after it (the positioner neither moved just
    before the sample nor moved during it).

    A NaN signal (the pipeline blanks saturated or overloaded channels) is marked saturated
    when the frame carried the SATURATED flag, so the fit counts it as such.
    """
    with sink.lock:
        ts = np.asarray(sink.t_samples, dtype=np.int64)
        sig = np.array(sink.signals, dtype=float).reshape(len(sink.signals), len(cfg.sensors))
        sat_frame = np.asarray(sink.saturated, dtype=bool)
        tt = np.asarray(sink.t_truth, dtype=np.int64)
        q = np.asarray(sink.q, dtype=float).reshape(-1, 2)
    if tt.size < 3 or ts.size == 0:
        raise CalibrationError(
            f"{source}: captured {ts.size} samples and {tt.size} SIM_TRUTH positions; a capture "
            "needs the positioner's positions (SIM_TRUTH) alongside the samples")
    order = np.argsort(tt, kind="stable")
    tt, q = tt[order], q[order]
    settle = max(int(settle_frames), 1)
    j = np.searchsorted(tt, ts, side="right") - 1          # truth at or before each sample
    ok = (j >= settle) & (j + 1 < tt.size)
    jj = np.clip(j, 0, tt.size - 2)
    moved = np.r_[True, np.any(np.abs(np.diff(q, axis=0)) > SAME_POINT_MM, axis=1)]
    last_move = np.maximum.accumulate(np.where(moved, np.arange(tt.size), 0))
    ok &= (jj - last_move[jj] >= settle) & ~moved[jj + 1]
    q1, q2 = q[jj[ok], 0], q[jj[ok], 1]
    y = sig[ok]
    sat = np.isnan(y) & sat_frame[ok][:, None]
    sensors = []
    for i, s in enumerate(cfg.sensors):
        t = s.transform()                                   # ^Si T_G
        u = t[0, 0] * q1 + t[0, 1] * q2 + t[0, 2]
        w = t[1, 0] * q1 + t[1, 1] * q2 + t[1, 2]
        sensors.append(SensorSweep(name=s.name, u=u, w=w, signal=y[:, i].copy(), saturated=sat[:, i]))
    stats = CaptureStats(n_samples=int(ts.size), n_truth=int(tt.size), n_kept=int(ok.sum()),
                         n_ambiguous=int((~ok).sum()))
    return Sweep(sensors=tuple(sensors), source=source), stats


def capture_sweep(cfg: PsnConfig, *, scenario: str | Path | Sequence[str | Path] | None = None,
                  port: str | None = None, timeout_s: float = 3600.0) -> Sweep:
    """Capture a sweep through the daemon's board link.

    :param scenario: one or more calibration-sweep scenarios: each runs the simulated board
        (fast pacing) on a pty as the positioner, and their sweeps are concatenated per sensor.
    :param port: a real board's port instead (not supported yet: a real positioner must report
        positions; see docs/calibration.md).
    :param timeout_s: wall-clock limit per scenario, s.
    """
    if port is not None:
        raise InputError("--capture --port needs a positioner that reports the cylinder's "
                         "position; only the simulated board's sweep (--sim) does so far. Capture "
                         "positions and readings to a CSV (docs/calibration.md) and fit that instead")
    if scenario is None:
        raise InputError("--capture needs --sim SCENARIO (a calibration-sweep scenario)")
    paths = [scenario] if isinstance(scenario, str | Path) else list(scenario)
    parts = [_capture_one(cfg, Path(p), timeout_s) for p in paths]
    if len(parts) == 1:
        return parts[0]
    merged = []
    for i, s in enumerate(cfg.sensors):
        ss = [p.sensors[i] for p in parts]
        merged.append(SensorSweep(
            name=s.name, u=np.concatenate([x.u for x in ss]), w=np.concatenate([x.w for x in ss]),
            signal=np.concatenate([x.signal for x in ss]),
            saturated=np.concatenate([x.saturated for x in ss])))
    return Sweep(sensors=tuple(merged), source=" + ".join(p.source for p in parts))


def _capture_one(cfg: PsnConfig, scenario_path: Path, timeout_s: float) -> Sweep:
    from psn_daemon.daemon.notify import Notifier
    from psn_daemon.daemon.runner import Daemon
    from psn_daemon.sim.board import SimBoard
    from psn_daemon.sim.scenario import load_scenario

    sc = load_scenario(scenario_path)
    if sc.sections.get("sweep") is None:
        raise InputError(f"{scenario_path}: not a calibration-sweep scenario (it has no 'sweep:' "
                         "section; see psn_daemon/sim/sweep.py)")
    # The board's world is the scenario's own PSN (the physical sensors, their true response);
    # the host side is the config being calibrated. Their sensors must be the same ones.
    board = SimBoard(sc, fast=True)
    names = board.world.sensor_names
    if names != cfg.sensor_names:
        raise InputError(f"{scenario_path}: the simulated board's sensors ({', '.join(names)}) "
                         f"differ from the config's ({', '.join(cfg.sensor_names)})")
    stop: list[Callable[[], None]] = []
    # Record exactly the sweep's board time (the last frame is one period short of it).
    sink = CaptureSink(board.scenario.duration_s, on_done=lambda: stop[0]())
    board.start()
    try:
        daemon = Daemon(cfg, board.port, sinks=[sink], status_socket=None, notifier=Notifier(env={}))
        stop.append(daemon.request_stop)
        t_end = time.monotonic() + timeout_s
        state: dict[str, Any] = {"n": -1, "timed_out": False, "shown_s": 0.0}
        # On a terminal: the seconds of board time captured, of the sweep's duration_s.
        bar = progress(board.scenario.duration_s, desc=f"capture {scenario_path.name} (board s)",
                       unit="s", unit_scale=True)

        def on_status(doc: dict[str, Any]) -> None:
            # Backstop: the scenario has ended and nothing more arrives.
            n = sink.n_samples
            if board.finished.is_set() and n == state["n"]:
                daemon.request_stop()
            state["n"] = n
            if time.monotonic() > t_end:
                state["timed_out"] = True
                daemon.request_stop()
            if board.error is not None:
                daemon.request_stop()
            t = sink.t_samples
            if t:
                done_s = (t[-1] - t[0]) * 1e-6
                bar.update(done_s - state["shown_s"])
                state["shown_s"] = done_s

        daemon.on_status = on_status
        log.info("capturing %s: %d sweep points, %.0f s of board time", scenario_path,
                 sc.sections["sweep"].n_points, board.scenario.duration_s)
        with bar:
            daemon.run()
    finally:
        board.stop()
    if board.error is not None:
        raise CalibrationError(f"{scenario_path}: the simulated board failed: {board.error}")
    if state["timed_out"]:
        raise CalibrationError(f"{scenario_path}: the capture did not finish within {timeout_s:g} s")
    sweep, st = align(sink, cfg, source=f"capture of {scenario_path}")
    log.info("captured %d samples, %d SIM_TRUTH; kept %d, %d ambiguous (positioner moving)",
             st.n_samples, st.n_truth, st.n_kept, st.n_ambiguous)
    return sweep
