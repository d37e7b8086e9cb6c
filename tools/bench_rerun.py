#!/usr/bin/env python3
"""What the rerun view costs the 1 kHz loop, measured in one process, rounds interleaved.

The daemon's own :class:`~psn_daemon.daemon.pipeline.Pipeline` is fed one SAMPLES frame per
millisecond (paced with the wall clock, as the board would), and each ``feed`` is timed: decode,
EKF, sink hooks. The rerun view is its own process (``psn-daemon view``) subscribed to the
daemon's Zenoh session, so what it costs the loop is the publishing (in the loop) and the
CPU its process takes on the same cores. Variants, in rotating order within every round so that
machine noise hits all of them alike:

- ``off``: no sink;
- ``zenoh``: the Zenoh sink publishing every estimate and the per-sensor detail, no subscriber
  (its own cost to the loop: ``tools/bench_zenoh.py``);
- ``zenoh+view``: the same with ``psn-daemon view --rrd --rerun-serve`` subscribed over TCP,
  writing the .rrd and serving gRPC as it does for ``psn-daemon run --rrd --rerun-serve``.

Prints per variant the median over rounds of the per-frame median and p99 (µs), and the ratios
against ``off`` and ``zenoh+view`` against ``zenoh``. The target: the view moves the loop's p99
by at most 10 % against publishing alone.

Usage::

    tools/bench_rerun.py                 # 5 rounds x 3 variants x 4 s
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
VARIANTS = ("off", "zenoh", "zenoh+view")


def one(variant: str, seconds: float, tmp: Path) -> tuple[float, float]:
    """(median, p99) of the per-frame feed time in µs for one variant."""
    import argparse
    import socket
    import subprocess

    from test_daemon_fakes import FakeBoard, psn4

    from psn_daemon.daemon.pipeline import Pipeline
    from psn_daemon.sinks.base import Sink
    from psn_daemon.sinks.zenoh_sink import create

    cfg = psn4()
    board = FakeBoard(cfg)
    sinks: list[Sink] = []
    view = None
    if variant.startswith("zenoh"):
        with socket.socket() as so:
            so.bind(("127.0.0.1", 0))
            ep = f"tcp/127.0.0.1:{so.getsockname()[1]}"
        z = create(cfg, argparse.Namespace(zenoh_listen=[ep], zenoh_device="bench"))
        if z is None:
            raise RuntimeError(f"the Zenoh session cannot open on {ep}")
        sinks.append(z)
        if variant == "zenoh+view":
            r, w = os.pipe()
            view = subprocess.Popen(
                [sys.executable, "-m", "psn_daemon.cli.main", "view", "--connect", ep, "--device",
                 "bench", "--rrd", str(tmp / f"{variant}.rrd"), "--rerun-serve", "0",
                 "--ready-fd", str(w)], pass_fds=(w,), stdin=subprocess.PIPE,
                stderr=subprocess.DEVNULL)
            os.close(w)
            os.read(r, 16)                      # subscribed and has the layout
            os.close(r)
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
    if view is not None:
        assert view.stdin is not None
        view.stdin.close()                      # the view finishes its file and exits
        view.wait(timeout=60)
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
    off, pub, full = (med[v][1] for v in VARIANTS)
    ratios = (f"p99 ratios: zenoh/off {pub / off:.3f}; zenoh+view/off {full / off:.3f}; "
              f"zenoh+view/zenoh {full / pub:.3f}")
    print(ratios)
    ok = full / pub <= 1.10
    target = (f"target: the view within 10 % of publishing alone at p99: "
              f"{'ok' if ok else 'MISSED'}")
    print(target)
    if a.markdown is not None:
        from psn_daemon.report_markdown import table, write_benchmark
        rows = [(f"`{v}`", f"{med[v][0]:.1f}", f"{med[v][1]:.1f}", f"{med[v][1] / off:.3f}")
                for v in VARIANTS]
        body = (f"Per-frame loop time (`Pipeline.feed`), µs: medians over {a.rounds} rounds of "
                f"{a.seconds:g} s at 1 kHz, variants in rotating order within each round.\n\n"
                + table(("variant", "median µs", "p99 µs", "p99 / off"), rows, "lrrr")
                + f"\n\n{ratios}.\n\n{target[0].upper()}{target[1:]}.")
        page = write_benchmark("bench_rerun", "Cost of the rerun view to the loop", body, a.markdown)
        print(f"wrote {page}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
