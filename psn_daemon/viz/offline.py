"""Write an offline run (``psn-daemon experiments``) to an .rrd through the same logging code as
the live sink, so a paper experiment opens in the viewer like a recorded daemon run.

An offline run has arrays, not Estimates: board time ``t`` (s), truth and estimate
``[q1, q1_dot, q2, q2_dot, lambda]`` (mm, mm/s, -) in G, the posterior's standard deviations,
the samples ``y`` (mV), NIS and sensors used. Only the diagonal of P is known, so the 2σ
ellipse is axis-aligned there, and h(x̂) is evaluated at the posterior (the live view shows it
at the prior).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from psn_daemon.config.rerun import RerunConfig
from psn_daemon.config.types import PsnConfig
from psn_daemon.messages import EstimateFlag, Health
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.viz.batch import EstimateColumns, RrdWriteError, ViewScales
from psn_daemon.viz.writer import ALL_DERIVED

log = logging.getLogger(__name__)

#: Rows per send_columns when writing a whole run (one chunk per entity and block).
BLOCK = 2000


def experiment_rrd_paths(path: Path, labels: list[str]) -> list[Path]:
    """One file per run: ``path`` itself for a single run, else ``<stem>-<label><suffix>``."""
    if len(labels) == 1:
        return [path]
    return [path.with_name(f"{path.stem}-{lab}{path.suffix or '.rrd'}") for lab in labels]


def write_run_rrd(path: str | Path, run: Any, cfg: PsnConfig, *, title: str = "") -> Path:
    """Write a :class:`psn_daemon.experiments.runner.RunResult` (duck-typed) to ``path``."""
    from psn_daemon.viz.recording import Recording

    arr = SensorArray.from_config(cfg)
    rec = Recording(RerunConfig(rrd=str(path)), arr, derive=ALL_DERIVED,
                    scales=ViewScales.from_config(cfg.filter.rate_hz, cfg.r_diag()))
    if not rec.info.active:
        raise RrdWriteError(f"cannot write {path}: {'; '.join(rec.info.problems)}")
    w = rec.writer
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
