"""Replay of a raw recording: the recorded wire segments through a fresh Pipeline, bit for bit.

The recorded wire segments go through the same :class:`~psn_daemon.daemon.pipeline.Pipeline` as
in the live loop, in the order and with the receive times they were recorded with, so every
estimate comes out identical to the live one (the EKF sees only board times and is
deterministic). ``verify`` checks that against the estimates recorded by the live run. The
command is ``psn-daemon replay`` (:mod:`psn_daemon.cli.replay`).
"""

from __future__ import annotations

import logging
import math
import struct
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from psn_daemon.client import StreamEstimate, decode
from psn_daemon.config import loads_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import ConfigError, InputError
from psn_daemon.messages import Estimate
from psn_daemon.offline import mcap_log
from psn_daemon.offline.signals_csv import ESTIMATE_COLUMNS
from psn_daemon.progress import enabled as progress_enabled
from psn_daemon.progress import progress
from psn_daemon.sinks.recorder import TOPIC_CONFIG, TOPIC_ESTIMATE, TOPIC_RAW, TOPIC_RESYNC

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplaySummary:
    """What a replay did. ``mismatches`` is only counted with ``verify``."""

    files: int
    raw_segments: int
    estimates: int
    recorded_estimates: int
    mismatches: int
    truncated_files: int
    first_mismatch: str = ""


def recorded_config(logs: Iterable[Path]) -> PsnConfig:
    """The config recorded in the first file of the recording.

    :raises InputError: if the log holds no config.
    """
    first = mcap_log.order_files(logs)[0]
    if not first.config_text:
        raise InputError(f"{first.path}: no config recorded; give one with --config")
    base = Path(first.config_source).parent if first.config_source else Path.cwd()
    if not base.is_dir():
        base = Path.cwd()
    log.info("using the config recorded in %s (from %s)", first.path, first.config_source or "?")
    try:
        return loads_config(first.config_text, source=f"{first.path}:config.yaml", base_dir=base)
    except ConfigError as exc:
        raise InputError(f"the config recorded in {first.path} does not load here ({exc}); give "
                         f"one with --config") from exc


def _reloaded(data: bytes, h: mcap_log.LogHeader) -> PsnConfig:
    base = Path(h.config_source).parent if h.config_source else Path.cwd()
    try:
        return loads_config(data.decode("utf-8"), source=f"{h.path}:reloaded config",
                            base_dir=base if base.is_dir() else Path.cwd())
    except (ConfigError, UnicodeDecodeError) as exc:
        raise InputError(f"{h.path}: a config the live run reloaded does not load here ({exc})"
                         ) from exc


def same_estimate(live: StreamEstimate, rep: Estimate) -> str:
    """"" when ``rep`` equals ``live`` bit for bit (health excepted; the track state and its
    age, and the recognition, where the recording carries them), else what differs."""
    diffs = []
    if live.seq != (rep.seq & 0xFFFFFFFF):
        diffs.append(f"seq {live.seq} vs {rep.seq}")
    if live.t_board_us != rep.t_board_us:
        diffs.append(f"t_board_us {live.t_board_us} vs {rep.t_board_us}")
    if live.t_host_ns != rep.t_host_ns:
        diffs.append(f"t_host_ns {live.t_host_ns} vs {rep.t_host_ns}")
    if live.x.tobytes() != np.asarray(rep.x, dtype="<f8").tobytes():
        diffs.append(f"x {live.x.tolist()} vs {np.asarray(rep.x).tolist()}")
    if live.P.tobytes() != np.asarray(rep.P, dtype="<f8").tobytes():
        diffs.append("P differs (max |dP| "
                     f"{float(np.nanmax(np.abs(live.P - np.asarray(rep.P)))):.3g})")
    if not (live.nis == rep.nis or (math.isnan(live.nis) and math.isnan(rep.nis))):
        diffs.append(f"nis {live.nis!r} vs {rep.nis!r}")
    if live.n_used != rep.n_used or int(live.flags) != int(rep.flags):
        diffs.append(f"n_used/flags {live.n_used}/{live.flags!r} vs {rep.n_used}/{rep.flags!r}")
    if live.track is not None:    # stream format 3 on: the supervisor's state, bit for bit too
        a, b = live.track_age_s, rep.track_age_s
        if live.track != rep.track or not (a == b or (math.isnan(a) and math.isnan(b))):
            diffs.append(f"track {live.track!r} {a!r} s vs {rep.track!r} {b!r} s")
    if live.version >= 4:         # stream format 4 on: the recognition, bit for bit too
        la = (live.object_p, live.size, live.size_sigma)
        ra = (rep.object_p, rep.size, rep.size_sigma)
        if live.object_class != rep.object_class or not all(
                u == v or (math.isnan(u) and math.isnan(v)) for u, v in zip(la, ra, strict=True)):
            diffs.append(f"object {live.object_class!r} {la!r} vs {rep.object_class!r} {ra!r}")
    return "; ".join(diffs)


def replay(logs: list[Path], cfg: PsnConfig, *, on_estimate: Callable[[Estimate], None] | None = None,
           verify: bool = False, sinks: Iterable[object] = (), follow_reloads: bool = True,
           show_progress: bool = False) -> ReplaySummary:
    """Feed the recorded raw segments of ``logs`` through a fresh Pipeline.

    :param on_estimate: called with every replayed estimate, in order.
    :param verify: compare each replayed estimate with the recorded one.
    :param sinks: passed to the Pipeline (e.g. a stream sink).
    :param follow_reloads: apply the filter tunings the live run reloaded (SIGHUP), where it
        did; off when the caller chose its own config (then they are logged and skipped).
    :param show_progress: draw a progress bar of the raw segments on a terminal
        (:func:`psn_daemon.progress.progress`; its time left needs the files' MCAP summaries).
    """
    from psn_daemon.daemon.pipeline import Pipeline

    headers = mcap_log.order_files(logs)
    pipe = Pipeline(cfg, sinks=tuple(sinks))  # type: ignore[arg-type]
    drawn = show_progress and progress_enabled()
    bar = progress(raw_segment_count(headers) if drawn else None, desc="replay", unit="segment",
                   unit_scale=True, quiet=not drawn)
    pending: deque[Estimate] = deque()
    n_raw = n_est = n_rec = n_bad = n_trunc = 0
    first_bad = ""
    session = None
    with bar:
        for h in headers:
            if session is not None and h.session != session:
                pipe.resync()  # another recording: a new connection as far as the pipeline goes
            session = h.session
            lf = mcap_log.LogFile(h.path)
            topics = (TOPIC_RAW, TOPIC_RESYNC, TOPIC_CONFIG) + ((TOPIC_ESTIMATE,) if verify else ())
            for m in lf.messages(topics):
                if m.topic == TOPIC_RAW:
                    n_raw += 1
                    bar.update(1)
                    for e in pipe.feed(m.data, m.t_host_ns):
                        n_est += 1
                        if on_estimate is not None:
                            on_estimate(e)
                        if verify:
                            pending.append(e)
                elif m.topic == TOPIC_RESYNC:
                    pipe.resync(m.t_host_ns)
                elif m.topic == TOPIC_CONFIG:
                    if follow_reloads:
                        pipe.set_filter_config(_reloaded(m.data, h))
                        log.info("%s: the live run reloaded its filter tuning here; so does replay",
                                 h.path)
                    else:
                        log.warning("%s: the live run reloaded its filter tuning (SIGHUP); not "
                                    "applied, since --config was given", h.path)
                else:
                    n_rec += 1
                    live = decode(m.data)
                    if not pending:
                        why = f"recorded estimate seq {live.seq} has no replayed counterpart"
                    else:
                        why = same_estimate(live, pending.popleft())
                    if why:
                        n_bad += 1
                        if not first_bad:
                            first_bad = f"{h.path}: estimate #{n_rec} (seq {live.seq}): {why}"
            n_trunc += lf.truncated
    if verify and pending and not n_trunc:
        # In a cut-off file the estimate of the last recorded segment may have been in the lost
        # chunk, so leftovers are expected there; in a complete recording they are a mismatch.
        n_bad += len(pending)
        first_bad = first_bad or f"{len(pending)} replayed estimates were not in the recording"
    return ReplaySummary(files=len(headers), raw_segments=n_raw, estimates=n_est,
                         recorded_estimates=n_rec, mismatches=n_bad, truncated_files=n_trunc,
                         first_mismatch=first_bad)


#: Columns of ``psn-daemon estimate``'s CSV (its writer is reused, so the formats cannot drift).
CSV_COLUMNS = ESTIMATE_COLUMNS


def raw_segment_count(headers: Iterable[mcap_log.LogHeader]) -> int | None:
    """How many raw segments the files hold, from their MCAP summaries (statistics), or None
    when a file has none (cut off by a crash, or written without statistics)."""
    total = 0
    for h in headers:
        try:
            with open(h.path, "rb") as f:
                summary = make_reader(f).get_summary()
        except (OSError, McapError, struct.error, ValueError, EOFError):
            return None
        if summary is None or summary.statistics is None:
            return None
        ids = [c.id for c in summary.channels.values() if c.topic == TOPIC_RAW]
        total += sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)
    return total
