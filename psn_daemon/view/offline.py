"""The offline paths of the view: ``psn-daemon replay --rrd`` and ``psn-daemon experiments
--rrd`` write their .rrd through the same drawing code as the live view
(:class:`psn_daemon.viz.recording.Recording`), with no Zenoh: the estimates and the per-sensor
step details (:class:`~psn_daemon.sinks.base.StepDetail`, the detail the loop builds and the
daemon publishes) are handed over in the caller's thread, so a replay faster than real time
loses nothing.

An offline experiment run has arrays, not Estimates: board time ``t`` (s), truth and estimate
``[q1, q1_dot, q2, q2_dot, lambda]`` (mm, mm/s, -) in G, the posterior's standard deviations,
the samples ``y`` (mV), NIS and sensors used. Only the diagonal of P is known, so the 2σ
ellipse is axis-aligned there, and h(x̂) is evaluated at the posterior (the live view shows it
at the prior).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.rerun import RerunConfig
from psn_daemon.config.types import PsnConfig
from psn_daemon.messages import Estimate, EstimateFlag, Health
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.sinks.base import Sink, StepDetail
from psn_daemon.viz.batch import Batch, DetailColumns, EstimateColumns, RrdWriteError, ViewScales
from psn_daemon.viz.writer import ALL_DERIVED

log = logging.getLogger(__name__)

#: Rows per send_columns when writing a whole experiment run (one chunk per entity and block).
BLOCK = 2000
#: The replay sink writes every this many estimates.
OFFLINE_BATCH = 500
#: The entity subtree of a device whose config names none (``zenoh.device``).
DEFAULT_DEVICE = "psn"
LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")


def device_name(cfg: PsnConfig) -> str:
    """The device name the daemon publishes under with this config (``zenoh: device:``), else
    :data:`DEFAULT_DEVICE`: the entity subtree of its data."""
    z = cfg.sections.get("zenoh")
    name = getattr(z, "device", None)
    return str(name) if name else DEFAULT_DEVICE


def drawing_settings(cfg: PsnConfig, rrd: str | Path) -> RerunConfig:
    """The config's ``rerun:`` drawing settings (trail, rates, windows) with only ``rrd`` as the
    output: an offline run serves no viewer."""
    base = cfg.sections.get("rerun") or RerunConfig()
    return dataclasses.replace(base, rrd=str(rrd), serve=False, spawn_viewer=False,
                               web_viewer_port=None)


def level_name(level: str) -> str:
    """A logging level as rerun's TextLog level (``WARNING`` → ``WARN``; unknown → ``INFO``)."""
    lv = level.upper()
    if lv == "WARNING":
        return "WARN"
    return lv if lv in LEVELS else "INFO"


def _open(path: str | Path, cfg: PsnConfig, derive: frozenset[str]) -> tuple[Any, str]:
    from psn_daemon.viz.recording import Recording

    dev = device_name(cfg)
    rec = Recording(drawing_settings(cfg, path), derive=derive, devices=[(
        dev, SensorArray.from_config(cfg), ViewScales.from_config(cfg.filter.rate_hz, cfg.r_diag()))])
    if not rec.info.active:
        raise RrdWriteError(f"cannot write {path}: {'; '.join(rec.info.problems)}")
    return rec, dev


class OfflineView(Sink):
    """A sink for ``psn-daemon replay --rrd``: every hook queues, and every
    :data:`OFFLINE_BATCH` estimates the queue is written, in the caller's thread.

    :param path: the .rrd file.
    :param cfg: the replay's config (sensors, filter, ``rerun:`` drawing settings).
    :param derive: events derived from the data (:data:`psn_daemon.viz.writer.ALL_DERIVED`).
    :raises RrdWriteError: (an OSError) when the file cannot be written.
    """

    name = "rerun"
    wants_detail = True

    def __init__(self, path: str | Path, cfg: PsnConfig, *,
                 derive: frozenset[str] = frozenset({"gain", "gated", "health"})) -> None:
        self.rec, self.device = _open(path, cfg, derive)
        # The same thinning of the detail as the daemon's publisher (zenoh.detail_rate_hz, by
        # the pipeline's sinks.base.DetailSchedule).
        from psn_daemon.config.zenoh import DEFAULT_DETAIL_RATE_HZ

        z = cfg.sections.get("zenoh")
        self.detail_rate_hz = z.detail_rate_hz if z is not None else DEFAULT_DETAIL_RATE_HZ
        self._est: list[Estimate] = []
        self._det_t: list[int] = []
        self._det: list[StepDetail] = []
        self._truth_t: list[int] = []
        self._truth_x: list[NDArray[np.float64]] = []
        self._ev: tuple[list[int], list[str], list[str]] = ([], [], [])
        self._pending: list[tuple[str, str]] = []     # events before any board time
        self._last_t: int | None = None
        self._closed = False
        self.rows = 0

    def on_estimate(self, est: Estimate, detail: StepDetail | None = None) -> None:
        if self._closed:
            return
        self._est.append(est)
        self._last_t = est.t_board_us
        if detail is not None:
            self._det_t.append(est.t_board_us)
            self._det.append(detail)
        if self._pending:
            for lv, tx in self._pending:
                self._event(est.t_board_us, lv, tx)
            self._pending = []
        if len(self._est) >= OFFLINE_BATCH:
            self._flush()

    def on_truth(self, t_board_us: int, x_true: NDArray[np.float64]) -> None:
        if not self._closed:
            self._truth_t.append(int(t_board_us))
            self._truth_x.append(np.asarray(x_true, dtype=float))

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        if self._closed:
            return
        t = t_board_us if t_board_us is not None else self._last_t
        if t is None:
            self._pending.append((level, text))
        else:
            self._event(int(t), level, text)

    def _event(self, t: int, level: str, text: str) -> None:
        self._ev[0].append(t)
        self._ev[1].append(level_name(level))
        self._ev[2].append(text)

    def _flush(self) -> None:
        b = Batch(est=EstimateColumns.from_estimates(self._est) if self._est else None,
                  det=DetailColumns.from_details(self._det_t, self._det) if self._det else None,
                  truth_t_us=np.array(self._truth_t, dtype=np.int64) if self._truth_t else None,
                  truth_x=np.array(self._truth_x) if self._truth_x else None,
                  ev_t_us=self._ev[0], ev_level=self._ev[1], ev_text=self._ev[2])
        self.rows += len(self._est)
        self._est, self._det_t, self._det = [], [], []
        self._truth_t, self._truth_x = [], []
        self._ev = ([], [], [])
        self.rec.write(b, self.device)

    def close(self) -> None:
        """Write what is queued and finish the file (footer); idempotent."""
        if self._closed:
            return
        for lv, tx in self._pending:
            self._event(self._last_t or 0, lv, tx)
        self._pending = []
        self._flush()
        self._closed = True
        self.rec.close()
        log.info("rerun: wrote %d estimates", self.rows)


def experiment_rrd_paths(path: Path, labels: list[str]) -> list[Path]:
    """One file per run: ``path`` itself for a single run, else ``<stem>-<label><suffix>``."""
    if len(labels) == 1:
        return [path]
    return [path.with_name(f"{path.stem}-{lab}{path.suffix or '.rrd'}") for lab in labels]


def write_run_rrd(path: str | Path, run: Any, cfg: PsnConfig, *, title: str = "") -> Path:
    """Write a :class:`psn_daemon.experiments.runner.RunResult` (duck-typed) to ``path``."""
    rec, dev = _open(path, cfg, ALL_DERIVED)
    w = rec.writers[dev]
    arr = w.arr
    t_us = np.round(np.asarray(run.t, dtype=float) * 1e6).astype(np.int64)
    n = len(t_us)
    x = np.asarray(run.estimate, dtype=float)
    sig = np.asarray(run.sigma, dtype=float)
    P = np.zeros((n, 5, 5))
    P[:, np.arange(5), np.arange(5)] = sig ** 2
    flags = np.zeros(n, dtype=np.int64)
    if n:
        flags[0] = int(EstimateFlag.REINIT)
    y = np.asarray(run.y, dtype=float)
    h = np.stack([np.where(m.valid, m.h, np.nan) for m in (measure(xi, arr) for xi in x)]) if n \
        else np.zeros((0, arr.m))
    w.write_events([int(t_us[0])] if n else [], ["INFO"], [f"offline run: {title or run.scenario} "
                                                          f"({run.tuning} tuning)"])
    for a in range(0, n, BLOCK):
        s = slice(a, a + BLOCK)
        est = EstimateColumns(t_us=t_us[s], x=x[s], P=P[s], nis=np.asarray(run.nis, dtype=float)[s],
                              n_used=np.asarray(run.n_used, dtype=np.int64)[s],
                              health=np.full(len(t_us[s]), int(Health.OK), dtype=np.int64),
                              flags=flags[s])
        w.write(est, None)
        w.write_signals(t_us[s], y[s], h[s])
        w.write_truth(t_us[s], np.asarray(run.truth, dtype=float)[s])
    rec.close()
    return Path(path)


def write_experiments_rrd(path: str | Path, results: list[Any], cfg: PsnConfig | None = None
                          ) -> list[Path]:
    """Write each :class:`psn_daemon.experiments.paper.ExperimentResult` to its own file (see
    :func:`experiment_rrd_paths`); ``cfg`` defaults to each scenario's own config."""
    from psn_daemon.config.loader import load_config
    from psn_daemon.experiments.paper import EXPERIMENTS, SCENARIO_DIR
    from psn_daemon.sim.scenario import load_scenario

    labels = [f"{r.key}-{r.run.tuning}" for r in results]
    out = []
    for p, r in zip(experiment_rrd_paths(Path(path), labels), results, strict=True):
        c = cfg
        if c is None:
            c = load_config(load_scenario(SCENARIO_DIR / EXPERIMENTS[r.key].scenario).config_path)
        out.append(write_run_rrd(p, r.run, c, title=f"Sec. {r.key} {r.title}"))
        log.info("wrote %s", p)
    return out
