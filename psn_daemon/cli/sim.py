"""``psn-daemon sim``: run the simulated PSN board behind a pseudo-terminal.

Prints the port to open (``/dev/pts/N``, or the ``--link`` path) on stdout, one line, then runs
until SIGINT/SIGTERM (or, with ``--exit-at-end``, until the scenario has been streamed; with
``--report-end`` it prints ``end`` then and runs on; ``--exit-with-parent PID`` stops it when
that process has gone). ``psn-daemon run --sim`` runs it so
(:class:`psn_daemon.sim.process.SimBoardProcess`).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from types import FrameType

log = logging.getLogger(__name__)

HELP = "run the simulated board (a scenario behind a pseudo-terminal) for the daemon to open"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, metavar="YAML",
                   help="scenario file (spec: psn-scenario/1), e.g. "
                        "config/scenarios/paper_4_1_stationary.yaml")
    p.add_argument("--config", metavar="YAML", default=None,
                   help="PSN config whose sensors the board's channels are (default: the scenario's config:)")
    p.add_argument("--fast", action="store_true",
                   help="as fast as the reader reads, instead of real time")
    p.add_argument("--link", metavar="PATH", default=None,
                   help="keep a symlink at PATH pointing to the current pty (stable across re-plugs)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's noise seed")
    p.add_argument("--exit-at-end", action="store_true",
                   help="exit once the scenario's duration_s has been streamed")
    p.add_argument("--report-end", action="store_true",
                   help="print a line 'end' on stdout once the scenario has been streamed "
                        "(and keep running)")
    p.add_argument("--exit-with-parent", type=int, default=None, metavar="PID",
                   help="exit when process PID (the parent) has gone")


def run(args: argparse.Namespace) -> int:
    from psn_daemon.config.loader import load_config
    from psn_daemon.sim.board import SimBoard
    from psn_daemon.sim.process import END_LINE

    cfg = load_config(args.config) if args.config else None
    board = SimBoard(args.scenario, cfg, fast=args.fast, link=args.link, seed=args.seed)
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        board.start()
        print(board.port, flush=True)
        print(f"psn-daemon sim: scenario {board.scenario.name!r} ({board.scenario.duration_s:g} s), "
              f"pty {board.pty_path}, {'fast' if args.fast else 'real-time'} pacing; "
              "Ctrl-C to stop", file=sys.stderr, flush=True)
        reported = False
        while not stop.wait(0.1):
            if board.error is not None:
                print(f"psn-daemon sim: board thread failed: {board.error!r}", file=sys.stderr)
                return 1
            if board.finished.is_set():
                if args.exit_at_end:
                    break
                if args.report_end and not reported:
                    print(END_LINE, flush=True)
                    reported = True
            if args.exit_with_parent is not None and os.getppid() != args.exit_with_parent:
                print("psn-daemon sim: the parent process has gone; stopping", file=sys.stderr)
                break
    finally:
        board.stop()
        for s, h in old.items():
            signal.signal(s, h)
    stats = board.stats()
    print("psn-daemon sim: stopped; " + ", ".join(f"{k}={v}" for k, v in stats.items() if v),
          file=sys.stderr)
    return 0
