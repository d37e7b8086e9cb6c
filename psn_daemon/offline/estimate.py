"""Offline estimation: a signals CSV through the EKF (eqs. (3)-(5)) into an estimates CSV.

Wiring only: reading and writing live in :mod:`psn_daemon.offline.signals_csv`, the filter in
:mod:`psn_daemon.estimation`. The time column is the filter's only clock (tau between rows).
The input is read and the output written a block of rows at a time; in between, each row goes
through :meth:`FastEkf.step_row <psn_daemon.estimation.fast_ekf.FastEkf.step_row>`, the same
arithmetic as the daemon's ``step_into``, so the numbers are those of a row-by-row run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.fast_ekf import FastEkf
from psn_daemon.offline.signals_csv import (
    BLOCK_BYTES,
    ESTIMATE_COLUMNS,
    EstimateWriter,
    iter_signal_blocks,
)
from psn_daemon.progress import progress

_N_USED = len(ESTIMATE_COLUMNS) - 1      # index of n_used in a row


@dataclass(frozen=True)
class EstimateSummary:
    """What an offline run did: rows written and the EKF's counters."""

    rows: int
    n_out_of_model: int
    n_gated: int
    n_rejected: int
    n_resets: int
    no_update_rows: int


def estimate_csv(cfg: PsnConfig, input_path: str | Path, output_path: str | Path, *,
                 quiet: bool | None = None, child: bool | None = None) -> EstimateSummary:
    """Run the EKF over every row of ``input_path``; write one estimate per row.

    On a terminal a progress bar counts the input's bytes (``quiet``: as
    :func:`psn_daemon.progress.progress`). An input of more than one block, when the load
    average leaves room for this process and another, has its estimates formatted by a second
    process while the filter runs (``child``: force that on or off).

    :raises InputError: for a malformed input (nothing is written to ``output_path`` then).
    :raises OSError: when the output cannot be written.
    """
    ekf = FastEkf(cfg)
    step = ekf.step_row
    no_update = 0
    try:
        size: int | None = os.stat(input_path).st_size
    except OSError:
        size = None                       # the reader reports it
    if child is None:
        # The filter takes one core; the child needs most of another.
        child = size is not None and size > BLOCK_BYTES and _idle_cpus() >= 1.5
    bar = progress(size, desc="estimate", unit="B", unit_scale=True, quiet=quiet)
    with EstimateWriter(output_path, child=child) as w, bar:
        done = 0
        for block in iter_signal_blocks(input_path, cfg.sensor_names):
            flat: list[float] = []
            add = flat.append
            extend = flat.extend
            for t, y in zip(block.t.tolist(), block.y.tolist(), strict=True):
                add(t)
                extend(step(t, y))
            no_update += flat[_N_USED::len(ESTIMATE_COLUMNS)].count(0)
            w.write_rows(flat)
            bar.update(block.bytes_read - done)
            done = block.bytes_read
        rows = w.rows
    return EstimateSummary(rows=rows, n_out_of_model=ekf.n_out_of_model, n_gated=ekf.n_gated,
                           n_rejected=ekf.n_rejected, n_resets=ekf.n_resets,
                           no_update_rows=no_update)


def _idle_cpus() -> float:
    """CPUs this process may use, less the load average of the last minute: whether a core is
    free for the formatting child (on a busy machine it would only take turns with the filter
    and cost the pipe on top)."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        load = 0.0
    return usable - load
