"""``psn-daemon replay LOG [LOG...]``: rerun the estimator on a raw log, bit for bit.

The recorded wire segments go through the same :class:`~psn_daemon.daemon.pipeline.Pipeline` as
in the live loop, in the order and with the receive times they were recorded with, so every
estimate comes out identical to the live one (the EKF sees only board times and is
deterministic). ``--verify`` checks that against the estimates recorded by the live run.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from psn_daemon.client import StreamEstimate, decode
from psn_daemon.config import load_config, loads_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import ConfigError, InputError
from psn_daemon.messages import Estimate
from psn_daemon.offline import mcap_log
from psn_daemon.offline.signals_csv import ESTIMATE_COLUMNS, EstimateWriter
from psn_daemon.sinks.recorder import TOPIC_CONFIG, TOPIC_ESTIMATE, TOPIC_RAW, TOPIC_RESYNC

log = logging.getLogger(__name__)

HELP = "rerun the estimator on recorded raw logs (MCAP) and write or verify the estimates"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", type=Path,
                   help="MCAP files of one recording (rotated files in any order) or several")
    p.add_argument("--config", "-c", type=Path, default=None,
                   help="config to estimate with (default: the one recorded in the log)")
    p.add_argument("--output", "-o", type=Path, default=None,
                   help="write the estimates as CSV, in the format of `psn-daemon estimate`")
    p.add_argument("--verify", action="store_true",
                   help="compare every replayed estimate with the one the live run recorded "
                        "(seq, board time, x, P, NIS, flags, bit for bit); exit 1 on a mismatch")
    p.add_argument("--stream", action="store_true",
                   help="also send the estimates to the config's stream destinations")
    # -- rerun (psn_daemon.sinks.rerun_sink): --rrd PATH writes the replay's rerun view --
    from psn_daemon.config.rerun import add_rrd_argument
    add_rrd_argument(p)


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
    """"" when ``rep`` equals ``live`` bit for bit (health excepted), else what differs."""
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
    return "; ".join(diffs)


def replay(logs: list[Path], cfg: PsnConfig, *, on_estimate: Callable[[Estimate], None] | None = None,
           verify: bool = False, sinks: Iterable[object] = (), follow_reloads: bool = True
           ) -> ReplaySummary:
    """Feed the recorded raw segments of ``logs`` through a fresh Pipeline.

    :param on_estimate: called with every replayed estimate, in order.
    :param verify: compare each replayed estimate with the recorded one.
    :param sinks: passed to the Pipeline (e.g. a stream sink).
    :param follow_reloads: apply the filter tunings the live run reloaded (SIGHUP), where it
        did; off when the caller chose its own config (then they are logged and skipped).
    """
    from psn_daemon.daemon.pipeline import Pipeline

    headers = mcap_log.order_files(logs)
    pipe = Pipeline(cfg, sinks=tuple(sinks))  # type: ignore[arg-type]
    pending: deque[Estimate] = deque()
    n_raw = n_est = n_rec = n_bad = n_trunc = 0
    first_bad = ""
    session = None
    for h in headers:
        if session is not None and h.session != session:
            pipe.resync()  # another recording: a new connection as far as the pipeline goes
        session = h.session
        lf = mcap_log.LogFile(h.path)
        topics = (TOPIC_RAW, TOPIC_RESYNC, TOPIC_CONFIG) + ((TOPIC_ESTIMATE,) if verify else ())
        for m in lf.messages(topics):
            if m.topic == TOPIC_RAW:
                n_raw += 1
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


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config) if args.config is not None else recorded_config(args.logs)
    sinks = []
    if args.stream:
        from psn_daemon.sinks.udp_stream import create
        s = create(cfg, None)
        if s is not None:
            sinks.append(s)
    if getattr(args, "rrd", None):  # -- rerun: the same view as live, written as it replays --
        from psn_daemon.sinks.rerun_sink import RerunSink
        sinks.append(RerunSink.offline(args.rrd, cfg, derive=frozenset({"gain", "gated", "health"})))
    try:
        with contextlib.ExitStack() as stack:
            on_est: Callable[[Estimate], None] | None = None
            if args.output is not None:
                # Atomic: the CSV appears only if the whole replay succeeds.
                w = stack.enter_context(EstimateWriter(args.output))

                def on_est(e: Estimate) -> None:
                    P = e.P
                    w.write(e.t_board_us * 1e-6, e.x, (P[0, 0], P[1, 1], P[2, 2], P[3, 3], P[4, 4]),
                            e.nis, e.n_used)

            summary = replay(list(args.logs), cfg, verify=args.verify, sinks=sinks,
                             on_estimate=on_est, follow_reloads=args.config is None)
    finally:
        for s in sinks:
            s.close()
    print(f"replayed {summary.raw_segments} raw segments from {summary.files} file(s): "
          f"{summary.estimates} estimates" +
          (f" ({summary.truncated_files} file(s) cut off, read to their last chunk)"
           if summary.truncated_files else ""), file=sys.stderr)
    if args.verify:
        if summary.mismatches:
            print(f"verify: {summary.mismatches} of {summary.recorded_estimates} estimates differ; "
                  f"first: {summary.first_mismatch}", file=sys.stderr)
            return 1
        print(f"verify: all {summary.recorded_estimates} recorded estimates reproduced bit for bit",
              file=sys.stderr)
    return 0
