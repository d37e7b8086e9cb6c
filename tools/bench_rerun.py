#!/usr/bin/env python3
"""The rerun sink's cost to the 1 kHz loop, measured in one process, rounds interleaved.

The daemon's own :class:`~psn_daemon.daemon.pipeline.Pipeline` is fed one SAMPLES frame per
millisecond (paced with the wall clock, as the board would), and each ``feed`` is timed: decode,
EKF, sink hooks. Variants, in rotating order within every round so that machine noise hits all
of them alike:

- ``off``: no sink;
- ``rerun``: the rerun sink (.rrd file and gRPC server, its logger process), ``detail: false``;
- ``detail-only``: a null sink that asks for StepDetail (the loop builds it at the sink's rate
  and on notable steps; no rerun at all: what asking for detail costs the loop by itself, as
  calibration capture does);
- ``rerun+detail``: the rerun sink with its per-sensor detail (the default view), which its
  logger process rebuilds from the wire: the loop builds no StepDetail for it.

Prints per variant the median over rounds of the per-frame median and p99 (µs), and the ratios
against ``off`` (and ``rerun+detail`` against ``detail-only``). The target: the rerun sink
moves the loop's p99 by at most 10 %, with and without the per-sensor detail (the default view
has it).

Usage::

    tools/bench_rerun.py                 # 5 rounds x 4 variants x 4 s
    tools/bench_rerun.py --rounds 3 --seconds 3
    tools/bench_rerun.py --markdown      # also write the table into docs/benchmarks.md
    tools/bench_rerun.py --quiet         # no progress bar on a terminal
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from psn_daemon.progress import progress, set_quiet  # noqa: E402
from psn_daemon.report_markdown import BENCHMARKS_PAGE  # noqa: E402

log = logging.getLogger("bench_rerun")
VARIANTS = ("off", "rerun", "detail-only", "rerun+detail")


def one(variant: str, seconds: float, tmp: Path) -> tuple[float, float]:
    """(median, p99) of the per-frame feed time in µs for one variant."""
    from test_daemon_fakes import FakeBoard, psn4

    from psn_daemon.config.rerun import RerunConfig
    from psn_daemon.daemon.pipeline import Pipeline
    from psn_daemon.sinks.base import Sink
    from psn_daemon.sinks.rerun_sink import RerunSink

    cfg = psn4()
    board = FakeBoard(cfg)
    sinks: list[Sink] = []
    if variant.startswith("rerun"):
        s = RerunSink(RerunConfig(rrd=str(tmp / f"{variant}.rrd"), serve=True, port=0,
                                  detail=variant == "rerun+detail"), cfg, announce=lambda line: None)
        s.wait_ready()
        sinks.append(s)
    elif variant == "detail-only":
        null = Sink()
        null.wants_detail = True
        sinks.append(null)
    p = Pipeline(cfg, sinks=tuple(sinks))
    p.feed(board.info_frame(), 0)
    n = int(seconds * 1000)
    frames = [f + b"\x00" for f in board.samples(n + 500).split(b"\x00") if f]
    ts = np.empty(len(frames))
    t0 = time.perf_counter()
    for k, f in enumerate(frames):
        target = t0 + k * 1e-3
        while True:
            now = time.perf_counter()
            if now >= target:
                break
            time.sleep(min(2e-4, target - now))
        a = time.perf_counter_ns()
        p.feed(f, a)
        ts[k] = time.perf_counter_ns() - a
    for s in sinks:
        s.close()
    t = ts[500:] / 1e3          # the first 0.5 s: caches, the filter's convergence
    return float(np.median(t)), float(np.percentile(t, 99))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=4.0, help="per variant and round")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_rerun "
                    "section (default docs/benchmarks.md)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    set_quiet(a.quiet)
    logging.basicConfig(level=logging.WARNING)
    res: dict[str, list[tuple[float, float]]] = {v: [] for v in VARIANTS}
    # one bar over the variant runs, updated between them (never inside a timed run)
    with tempfile.TemporaryDirectory(prefix="psn-bench-rerun-") as td, \
            progress(a.rounds * len(VARIANTS), desc="bench_rerun", unit="run") as bar:
        for r in range(a.rounds):
            order = VARIANTS[r % len(VARIANTS):] + VARIANTS[:r % len(VARIANTS)]
            for v in order:
                bar.set_postfix_str(v)
                res[v].append(one(v, a.seconds, Path(td)))
                bar.update(1)
            bar.write(f"round {r + 1}/{a.rounds}: " + ", ".join(
                f"{v} p99 {res[v][-1][1]:.0f}" for v in VARIANTS))
    med = {v: (float(np.median([x[0] for x in res[v]])), float(np.median([x[1] for x in res[v]])))
           for v in VARIANTS}
    print(f"\nper-frame loop time (Pipeline.feed), µs, median over {a.rounds} rounds of "
          f"{a.seconds:g} s at 1 kHz; load average {os.getloadavg()[0]:.2f}")
    for v in VARIANTS:
        print(f"  {v:<13} median {med[v][0]:7.1f}   p99 {med[v][1]:7.1f}")
    off, rr_, det, full = (med[v][1] for v in VARIANTS)
    ratios = (f"p99 ratios: rerun/off {rr_ / off:.3f}; detail-only/off {det / off:.3f}; "
              f"rerun+detail/off {full / off:.3f}; rerun+detail/detail-only {full / det:.3f}")
    print(ratios)
    ok_plain, ok_full = rr_ / off <= 1.10, full / off <= 1.10
    target = (f"target: the rerun sink within 10 % of off at p99: without detail "
              f"{'ok' if ok_plain else 'MISSED'}, with detail {'ok' if ok_full else 'MISSED'}")
    print(target)
    if a.markdown is not None:
        from psn_daemon.report_markdown import table, write_benchmark
        rows = [(f"`{v}`", f"{med[v][0]:.1f}", f"{med[v][1]:.1f}", f"{med[v][1] / off:.3f}")
                for v in VARIANTS]
        body = (f"Per-frame loop time (`Pipeline.feed`), µs: medians over {a.rounds} rounds of "
                f"{a.seconds:g} s at 1 kHz, variants in rotating order within each round.\n\n"
                + table(("variant", "median µs", "p99 µs", "p99 / off"), rows, "lrrr")
                + f"\n\n{ratios}.\n\n{target[0].upper()}{target[1:]}.")
        page = write_benchmark("bench_rerun", "Cost of the rerun sink to the loop", body, a.markdown)
        print(f"wrote {page}")
    return 0 if ok_plain and ok_full else 1


if __name__ == "__main__":
    sys.exit(main())
