"""``psn-daemon replay LOG [LOG...]``: rerun the estimator on a raw log, bit for bit.

The recorded wire segments go through the same :class:`~psn_daemon.daemon.pipeline.Pipeline` as
in the live loop (:mod:`psn_daemon.offline.replay`), so every estimate comes out identical to
the live one; ``--verify`` checks that against the estimates recorded by the live run. On a
terminal a progress bar shows the segments replayed, their rate and the time left.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from psn_daemon.messages import Estimate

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
    # -- rerun (psn_daemon.view.offline): --rrd PATH writes the replay's rerun view --
    from psn_daemon.config.rerun import add_rrd_argument
    add_rrd_argument(p)


def run(args: argparse.Namespace) -> int:
    from psn_daemon.config import load_config
    from psn_daemon.offline.replay import recorded_config, replay
    from psn_daemon.offline.signals_csv import EstimateWriter

    cfg = load_config(args.config) if args.config is not None else recorded_config(args.logs)
    sinks = []
    if args.stream:
        from psn_daemon.sinks.udp_stream import create
        s = create(cfg, None)
        if s is not None:
            sinks.append(s)
    if getattr(args, "rrd", None):  # -- rerun: the same view as live, written as it replays --
        from psn_daemon.view.offline import OfflineView
        sinks.append(OfflineView(args.rrd, cfg))
    try:
        with contextlib.ExitStack() as stack:
            on_est: Callable[[Estimate], None] | None = None
            if args.output is not None:
                # Atomic: the CSV appears only if the whole replay succeeds.
                w = stack.enter_context(EstimateWriter(args.output))

                def on_est(e: Estimate) -> None:
                    P = e.P
                    w.write(e.t_board_us * 1e-6, e.x, (P[0, 0], P[1, 1], P[2, 2], P[3, 3], P[4, 4]),
                            e.nis, e.n_used, e.track, e.track_age_s,
                            (int(e.object_class), e.object_p, e.size, e.size_sigma))

            summary = replay(list(args.logs), cfg, verify=args.verify, sinks=sinks,
                             on_estimate=on_est, follow_reloads=args.config is None,
                             show_progress=True)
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
