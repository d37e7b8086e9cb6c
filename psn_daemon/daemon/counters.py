"""Running counters of the pipeline, and the decoder's stats as a plain dict."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any


@dataclass
class PipelineCounters:
    """Running totals since the pipeline was built (across reconnects). Mutable on purpose:
    the loop bumps them per frame without allocating.

    ``nis_avg`` and ``dof_avg`` are EWMAs of the NIS and of the number of sensors used, since the
    last re-initialisation after a burn-in of ``pipeline.NIS_BURN_IN`` estimates (NaN before); for a
    consistent filter ``nis_avg ≈ dof_avg`` (the NIS is chi² with n_used degrees of freedom).
    """

    bytes: int = 0
    frames: int = 0
    samples: int = 0
    estimates: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0
    frame_errors: int = 0
    seq_gaps: int = 0
    lost_frames: int = 0
    reinits: int = 0
    reboots: int = 0
    time_gaps: int = 0
    diverged: int = 0
    rejected: int = 0
    out_of_model: int = 0
    gated: int = 0
    saturated: int = 0
    no_update: int = 0
    #: acquisitions that followed a lost track (also counted in ``reinits``)
    reacquisitions: int = 0
    samples_before_info: int = 0
    nacks: int = 0
    board_logs: int = 0
    truth: int = 0
    sink_errors: int = 0
    nis_avg: float = math.nan
    dof_avg: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: decoder counters that count damaged or unusable frames
FRAME_ERROR_KEYS = ("crc_errors", "cobs_errors", "truncated", "oversize", "unknown_types",
                     "malformed", "version_mismatches")


def stats_dict(stats: Any) -> dict[str, int]:
    """Integer fields of a stats object (dataclass, dict or plain object)."""
    if hasattr(stats, "__dataclass_fields__"):
        return {f.name: int(getattr(stats, f.name)) for f in fields(stats)
                if isinstance(getattr(stats, f.name), int)}
    if isinstance(stats, dict):
        return {k: int(v) for k, v in stats.items() if isinstance(v, int)}
    return {k: int(v) for k, v in vars(stats).items() if isinstance(v, int)}
