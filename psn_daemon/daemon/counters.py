"""Running counters of the pipeline, and the decoder's stats summed over connections."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any


@dataclass
class PipelineCounters:
    """Running totals since the pipeline was built (across reconnects). Mutable on purpose:
    the loop bumps them per frame without allocating.

    ``nis_avg`` and ``dof_avg`` are the supervisor's EWMAs of the NIS and of the number of
    sensors used while tracking, after a burn-in of its ``nis_burn_in`` samples (NaN before); for
    a consistent filter ``nis_avg ≈ dof_avg`` (the NIS is chi² with n_used degrees of freedom).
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

    def take_decoder(self, st: dict[str, int]) -> None:
        """Copy the decoder's error counts (:meth:`DecoderTotals.totals`) into these."""
        self.crc_errors = st.get("crc_errors", 0)
        self.garbage_bytes = st.get("garbage_bytes", 0)
        self.seq_gaps = st.get("seq_gaps", 0)
        self.lost_frames = st.get("lost_frames", 0)
        self.frame_errors = sum(st.get(k, 0) for k in FRAME_ERROR_KEYS)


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


class DecoderTotals:
    """The stream decoder's counters summed over every connection: a reconnect starts a fresh
    decoder (:meth:`Pipeline.resync <psn_daemon.daemon.pipeline.Pipeline.resync>`), whose
    counts add to those of the decoders before it."""

    def __init__(self) -> None:
        self._base: dict[str, int] = {}

    def fold(self, stats: Any) -> None:
        """Add a decoder's final ``stats`` to the base (before it is replaced)."""
        for k, v in stats_dict(stats).items():
            self._base[k] = self._base.get(k, 0) + v

    def totals(self, stats: Any) -> dict[str, int]:
        """The base plus the current decoder's ``stats``, by name (sorted)."""
        cur = stats_dict(stats)
        base = self._base
        return {k: base.get(k, 0) + cur.get(k, 0) for k in sorted(set(cur) | set(base))}
