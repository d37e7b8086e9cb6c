"""Offline estimation: a signals CSV through the supervisor and its EKFs (eqs. (3)-(5)) into an
estimates CSV.

Wiring only: reading and writing live in :mod:`psn_daemon.offline.signals_csv`, the supervisor
in :mod:`psn_daemon.estimation.supervisor` (with ``object.candidates``, the recognition bank of
:mod:`psn_daemon.estimation.bank`). The time column is the only clock (tau between
rows); a step longer than ``filter.max_gap_s`` restarts the supervisor, as a gap in board time
does in the daemon, and the data acquire the object again. Each row gets what the daemon's
estimate carries: :meth:`Supervisor.published
<psn_daemon.estimation.supervisor.Supervisor.published>` (NaN while NO_OBJECT, the last lock
while LOST), the stepped filter's NIS and sensors used, the track state and the time in it,
and the recognition (object class, probability, size and its sigma).
The input is read and the output written a block of rows at a time; in between, each row goes
through :meth:`Supervisor.step <psn_daemon.estimation.supervisor.Supervisor.step>`, so the
numbers are those of a row-by-row run.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

from psn_daemon.config.types import PsnConfig
from psn_daemon.estimation.bank import make_supervisor, row_functions
from psn_daemon.messages import TrackState
from psn_daemon.offline.signals_csv import (
    BLOCK_BYTES,
    EstimateWriter,
    iter_signal_blocks,
)
from psn_daemon.progress import progress

log = logging.getLogger(__name__)
_NAN = math.nan
_TRACKING = TrackState.TRACKING


@dataclass(frozen=True)
class EstimateSummary:
    """What an offline run did: rows written, the stepped filters' counters (summed over the
    rows, as the daemon's status counts them) and the supervisor's.

    :param n_resets: supervisor restarts at a gap in the time column beyond ``max_gap_s``.
    :param acquisitions: acquisitions started (new filters from the data).
    :param reacquisitions: locks regained after a loss.
    :param tracking_rows: rows whose state is TRACKING.
    :param transitions: track state changes.
    """

    rows: int
    n_out_of_model: int
    n_gated: int
    n_rejected: int
    n_resets: int
    no_update_rows: int
    acquisitions: int = 0
    reacquisitions: int = 0
    tracking_rows: int = 0
    transitions: int = 0


def estimate_csv(cfg: PsnConfig, input_path: str | Path, output_path: str | Path, *,
                 quiet: bool | None = None, child: bool | None = None) -> EstimateSummary:
    """Run the supervisor over every row of ``input_path``; write one estimate per row.

    On a terminal a progress bar counts the input's bytes (``quiet``: as
    :func:`psn_daemon.progress.progress`). An input of more than one block, when the load
    average leaves room for this process and another, has its estimates formatted by a second
    process while the filter runs (``child``: force that on or off).

    :raises InputError: for a malformed input (nothing is written to ``output_path`` then).
    :raises OSError: when the output cannot be written.
    """
    sup = make_supervisor(cfg, use_x0=cfg.filter.x0 is not None)
    # the row's numbers as Python floats (published_diag: published()'s x and diag(P) without
    # its arrays; the recognition's four), so a block's rows go to the writer with no numpy
    # per row for the paper's cylinder
    row_of, rec_of = row_functions(sup)
    step, age = sup.step, sup.time_in_state
    events = sup.events
    max_gap = cfg.filter.max_gap_s
    t_prev = _NAN
    no_update = tracking = out_of_model = gated = rejected = gaps = transitions = 0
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
            extend = flat.extend
            for t, y in zip(block.t.tolist(), block.y.tolist(), strict=True):
                if t - t_prev > max_gap:
                    gaps += 1
                    sup.restart(t, f"gap of {t - t_prev:.3f} s in the time column "
                                   f"(max_gap_s {max_gap:g})")
                t_prev = t
                state = step(t, y)
                trk = sup.track
                if trk is None:
                    extend((t, *row_of(), _NAN, 0, state, age(), *rec_of()))
                    no_update += 1
                else:
                    o = trk.out
                    n_used = o.n_used
                    extend((t, *row_of(), o.nis, n_used, state, age(), *rec_of()))
                    if not n_used:
                        no_update += 1
                    if o.n_out_of_model:
                        out_of_model += o.n_out_of_model
                    if o.n_gated:
                        gated += o.n_gated
                    if o.rejected:
                        rejected += 1
                if state is _TRACKING:
                    tracking += 1
            if events:
                transitions += len(events)
                for tr in events:
                    log.debug("t = %.6f s: track %s -> %s: %s", tr.t, tr.old.name, tr.new.name,
                              tr.reason)
                events.clear()
            w.write_rows(flat)
            bar.update(block.bytes_read - done)
            done = block.bytes_read
        rows = w.rows
    return EstimateSummary(rows=rows, n_out_of_model=out_of_model, n_gated=gated,
                           n_rejected=rejected, n_resets=gaps, no_update_rows=no_update,
                           acquisitions=sup.acquisitions, reacquisitions=sup.reacquisitions,
                           tracking_rows=tracking, transitions=transitions)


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
