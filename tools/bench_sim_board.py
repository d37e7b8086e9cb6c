#!/usr/bin/env python3
"""Simulated board over a real pty: fast-mode speed and real-time rate accuracy (long runs).

Two measurements, each a median over ``--repeats`` runs, read with pyserial + StreamDecoder as
the daemon reads:

* ``fast``: wall time to stream ``--fast-s`` seconds of board time at ``--rate`` Hz in fast
  mode; the peer is real-time pacing of the same board time (its wall time is the board time),
  so ``x real time`` is the speed-up.
* ``real``: a real-time run of ``--real-s`` seconds: the rate measured from board timestamps and
  from the host clock, their error against the commanded rate, frame lateness percentiles
  (arrival against the board's schedule) and lost frames.

Usage: ``.venv/bin/python tools/bench_sim_board.py [--rate 1000] [--fast-s 60] [--real-s 60]
[--markdown] [-q]``

On a terminal a progress bar counts the board time streamed so far (all runs together), with
rate and time left.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import serial

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import firmware_protocol as fp  # noqa: E402
from psn_daemon.progress import progress, set_quiet  # noqa: E402
from psn_daemon.report_markdown import BENCHMARKS_PAGE, table, write_benchmark  # noqa: E402
from psn_daemon.sim.board import SimBoard  # noqa: E402
from psn_daemon.sim.scenario import loads_scenario  # noqa: E402


def _scenario(duration_s: float):
    text = (f"spec: psn-scenario/1\nname: bench\nduration_s: {duration_s}\nseed: 1\n"
            f"config: {ROOT / 'config' / 'psn4.yaml'}\n"
            "trajectory: {kind: sinusoid, start: [0.0, 90.0], amplitude: 8.0, frequency_hz: 0.5}\n")
    return loads_scenario(text, source="<bench>", base_dir=ROOT)


def run_once(duration_s: float, rate_hz: int, fast: bool,
             on_second: Callable[[float], object] | None = None) -> dict[str, float]:
    """One run of ``duration_s`` of board time; ``on_second(1.0)`` after every ``rate_hz``
    frames received (after the frames' arrival times are taken, so it delays none of them)."""
    with SimBoard(_scenario(duration_s), fast=fast) as board:
        ser = serial.Serial(board.port, timeout=0.05)
        dec = fp.StreamDecoder()
        ser.write(fp.encode_frame(fp.Start(rate_hz, 0xF), 0))
        host_t: list[float] = []
        board_t: list[int] = []
        t0 = time.monotonic()
        done = False
        next_second = rate_hz
        while not done:
            data = ser.read(ser.in_waiting or 1)
            now = time.monotonic()
            for f in dec.feed(data):
                if isinstance(f.msg, fp.Samples):
                    host_t.append(now)
                    board_t.append(f.msg.t_us)
                elif isinstance(f.msg, fp.Status) and f.msg.state == fp.BoardState.IDLE and board_t:
                    done = True
            if on_second is not None and len(board_t) >= next_second:
                on_second(1.0)
                next_second += rate_hz
        wall = time.monotonic() - t0
        ser.close()
    unwrap = fp.TimestampUnwrapper()
    tb = np.array([unwrap.unwrap(t) for t in board_t]) * 1e-6
    th = np.array(host_t)
    n = len(tb)
    late = (th - th[0]) - (tb - tb[0])
    late -= late.min()
    return {"wall_s": wall, "frames": n, "lost": dec.stats.lost_frames,
            "rate_board_hz": (n - 1) / (tb[-1] - tb[0]), "rate_host_hz": (n - 1) / (th[-1] - th[0]),
            "late_p50_ms": float(np.percentile(late, 50) * 1e3),
            "late_p99_ms": float(np.percentile(late, 99) * 1e3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=int, default=1000, help="sweep rate, Hz")
    ap.add_argument("--fast-s", type=float, default=60.0, help="board time of the fast runs, s")
    ap.add_argument("--real-s", type=float, default=60.0, help="length of the real-time run, s")
    ap.add_argument("--repeats", type=int, default=3, help="fast-mode runs (median)")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_sim_board "
                    "section (default docs/benchmarks.md)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    set_quiet(args.quiet)

    total_s = args.repeats * args.fast_s + args.real_s
    with progress(total_s, desc="bench_sim_board", unit="board-s") as bar:
        bar.set_postfix_str("fast")
        fast = [run_once(args.fast_s, args.rate, True, bar.update) for _ in range(args.repeats)]
        wall = statistics.median(r["wall_s"] for r in fast)
        lost_fast = max(r["lost"] for r in fast)
        bar.write(f"fast: {args.fast_s:g} s of board time at {args.rate} Hz in {wall:.2f} s (median "
                  f"of {args.repeats}); real-time peer {args.fast_s:g} s: x{args.fast_s / wall:.1f} "
                  f"real time; lost {lost_fast}")
        bar.set_postfix_str("real time")
        r = run_once(args.real_s, args.rate, False, bar.update)
    rows = [("fast", f"wall time for {args.fast_s:g} s of board time (median of {args.repeats})",
             f"{wall:.2f} s", f"x{args.fast_s / wall:.1f} real time; lost {lost_fast}")]
    for key in ("rate_board_hz", "rate_host_hz"):
        err = (r[key] / args.rate - 1.0) * 100
        print(f"real: {key} {r[key]:.3f} ({err:+.4f} % of {args.rate} Hz)")
        rows.append(("real", f"rate from the {'board' if 'board' in key else 'host'} clock",
                     f"{r[key]:.3f} Hz", f"{err:+.4f} % of {args.rate} Hz"))
    print(f"real: lateness p50 {r['late_p50_ms']:.2f} ms, p99 {r['late_p99_ms']:.2f} ms; "
          f"frames {r['frames']}, lost {r['lost']}")
    rows.append(("real", "lateness against the board's schedule, p50 / p99",
                 f"{r['late_p50_ms']:.2f} / {r['late_p99_ms']:.2f} ms",
                 f"frames {r['frames']}, lost {r['lost']}"))
    if args.markdown is not None:
        body = (f"The simulated board over a real pty at {args.rate} Hz, read with pyserial and "
                f"`StreamDecoder` as the daemon reads; the real-time run lasts {args.real_s:g} s.\n\n"
                + table(("run", "measure", "value", "against"), rows, "llrl"))
        print(f"wrote {write_benchmark('bench_sim_board', 'Simulated board', body, args.markdown)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
