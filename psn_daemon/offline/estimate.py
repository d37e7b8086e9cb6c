"""Offline estimation: a signals CSV through the EKF (eqs. (3)-(5)) into an estimates CSV.

Wiring only: reading and writing live in :mod:`psn_daemon.offline.signals_csv`, the filter in
:mod:`psn_daemon.estimation`. The time column is the filter's only clock (tau between rows).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.fast_ekf import FastEkf, StepOut
from psn_daemon.offline.signals_csv import EstimateWriter, iter_signals


@dataclass(frozen=True)
class EstimateSummary:
    """What an offline run did: rows written and the EKF's counters."""

    rows: int
    n_out_of_model: int
    n_gated: int
    n_rejected: int
    n_resets: int
    no_update_rows: int


def estimate_csv(cfg: PsnConfig, input_path: str | Path, output_path: str | Path
                 ) -> EstimateSummary:
    """Run the EKF over every row of ``input_path``; write one estimate per row.

    :raises InputError: for a malformed input (nothing is written to ``output_path`` then).
    :raises OSError: when the output cannot be written.
    """
    ekf = FastEkf(cfg)
    out = StepOut(ekf.m)
    no_update = 0
    with EstimateWriter(output_path) as w:
        for _line, t, y in iter_signals(input_path, cfg.sensor_names):
            ekf.step_into(t, y, out)
            P = out.P
            w.write(t, out.x, (P[0, 0], P[1, 1], P[2, 2], P[3, 3], P[4, 4]), out.nis,
                    out.n_used)
            no_update += out.n_used == 0
        rows = w.rows
    return EstimateSummary(rows=rows, n_out_of_model=ekf.n_out_of_model, n_gated=ekf.n_gated,
                           n_rejected=ekf.n_rejected, n_resets=ekf.n_resets,
                           no_update_rows=no_update)
