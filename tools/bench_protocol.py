#!/usr/bin/env python3
"""Decode throughput of the pure-Python protocol codec, in frames/s, with headroom against 1 kHz.

Streams of SAMPLES frames (4 and 64 channels) are decoded several ways; each figure is the
median over ``--repeats`` runs. Peers measured in the same run:

* ``floor``: bytes.split + cobs.decode + crc_hqx only, no header or payload parsing; the cost
  every COBS/CRC-16 decoder in Python pays, so ``x floor`` is this codec's parsing overhead.
* ``decode_frame``: the pure framer called frame by frame on a buffer fed 4 kB reads (pymodbus
  style), without the stream decoder's split fast path.

Usage: ``.venv/bin/python tools/bench_protocol.py [--repeats 7] [--frames 20000] [--markdown]``
"""

from __future__ import annotations

import argparse
import binascii
import random
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

from cobs import cobs

from firmware_protocol import Frame, Samples, StreamDecoder, decode_frame, encode_frame
from psn_daemon.report_markdown import BENCHMARKS_PAGE, table, write_benchmark

RATE_HZ = 1000.0
"""Board rate the headroom is measured against, Hz."""


def make_stream(n_frames: int, n_channels: int, *, fault_rate: float = 0.0, seed: int = 1) -> bytes:
    """Wire bytes of ``n_frames`` SAMPLES frames; ``fault_rate`` of them get one bit flipped."""
    rng = random.Random(seed)
    ch = tuple(range(n_channels))
    offsets = tuple(15 * c for c in ch)
    parts = []
    for i in range(n_frames):
        msg = Samples(i * 1000, ch, offsets, tuple(rng.getrandbits(12) for _ in ch),
                      tuple(rng.randrange(4) for _ in ch), tuple(rng.choice((0, 0, 0, 1)) for _ in ch))
        w = encode_frame(msg, i)
        if fault_rate and rng.random() < fault_rate:
            b = bytearray(w)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            w = bytes(b)
        parts.append(w)
    return b"".join(parts)


def chunks(data: bytes, size: int) -> list[bytes]:
    return [data[i:i + size] for i in range(0, len(data), size)]


def run_stream(pieces: list[bytes]) -> int:
    dec = StreamDecoder()
    n = 0
    for p in pieces:
        n += len(dec.feed(p))
    return n


def run_framer(pieces: list[bytes]) -> int:
    """Pure framer as a pymodbus-style reader uses it: append each read, consume ``used``."""
    n = 0
    buf = b""
    for p in pieces:
        buf += p
        while True:
            used, res = decode_frame(buf)
            if used == 0:
                break
            if type(res) is Frame:
                n += 1
            buf = buf[used:]
    return n


def run_floor(data: bytes) -> int:
    n = 0
    dec, crc = cobs.decode, binascii.crc_hqx
    for seg in data.split(b"\x00"):
        if seg and not crc(dec(seg), 0xFFFF):
            n += 1
    return n


def median_rate(fn: Callable[[], int], n_expected: int, repeats: int) -> float:
    """Median frames/s of ``fn`` over ``repeats`` runs; checks it decoded what it should."""
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        dt = time.perf_counter() - t0
        if n < n_expected:
            raise SystemExit(f"benchmark decoded {n} frames, expected at least {n_expected}")
        rates.append(n / dt)
    return statistics.median(rates)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="runs per figure; the median is printed")
    ap.add_argument("--frames", type=int, default=20000, help="frames per 4-channel stream")
    ap.add_argument("--markdown", type=Path, nargs="?", const=BENCHMARKS_PAGE, default=None,
                    metavar="PATH", help="also write the table into this page's bench_protocol "
                    "section (default docs/benchmarks.md)")
    args = ap.parse_args(argv)
    md_rows: list[tuple[str, ...]] = []

    print(f"python {sys.version.split()[0]}, median of {args.repeats} runs, headroom = rate / {RATE_HZ:g} Hz")
    print(f"{'stream':<22}{'method':<30}{'frames/s':>12}{'headroom':>10}{'x floor':>9}")
    worst_4ch = float("inf")
    for n_channels, n_frames in ((4, args.frames), (64, max(1000, args.frames // 8))):
        data = make_stream(n_frames, n_channels)
        faulty = make_stream(n_frames, n_channels, fault_rate=0.01, seed=2)
        frame_len = len(data) // n_frames
        floor = median_rate(lambda d=data: run_floor(d), n_frames, args.repeats)
        label = f"{n_channels} ch ({frame_len} B/frame)"
        rows: list[tuple[str, float]] = [("floor: split+cobs+crc", floor)]
        for size in (4096, 64):
            pieces = chunks(data, size)
            rows.append((f"StreamDecoder, {size} B chunks",
                         median_rate(lambda p=pieces: run_stream(p), n_frames, args.repeats)))
        pieces = chunks(faulty, 4096)
        rows.append(("StreamDecoder, 1 % bit flips", median_rate(
            lambda p=pieces: run_stream(p), int(n_frames * 0.98), args.repeats)))
        pieces = chunks(data, 4096)
        rows.append(("decode_frame, 4096 B reads", median_rate(lambda p=pieces: run_framer(p), n_frames,
                                                                args.repeats)))
        for name, rate in rows:
            print(f"{label:<22}{name:<30}{rate:>12,.0f}{rate / RATE_HZ:>9.0f}x{rate / floor:>9.2f}")
            md_rows.append((label, name, f"{rate:,.0f}", f"{rate / RATE_HZ:.0f}x", f"{rate / floor:.2f}"))
            if n_channels == 4 and name.startswith("StreamDecoder"):
                worst_4ch = min(worst_4ch, rate)
    verdict = "meets" if worst_4ch >= 20 * RATE_HZ else "MISSES"
    summary = (f"4-channel StreamDecoder worst case: {worst_4ch / RATE_HZ:.0f}x headroom at 1 kHz "
               f"({verdict} the 20x target)")
    print(summary)
    if args.markdown is not None:
        body = (f"Decoded frames/s, median of {args.repeats} runs; headroom = rate / "
                f"{RATE_HZ:g} Hz; `x floor` = rate / the floor's rate in the same run.\n\n"
                + table(("stream", "method", "frames/s", "headroom", "x floor"), md_rows, "llrrr")
                + f"\n\n{summary}.")
        print(f"wrote {write_benchmark('bench_protocol', 'Protocol decode throughput', body, args.markdown)}")
    return 0 if worst_4ch >= 20 * RATE_HZ else 1


if __name__ == "__main__":
    raise SystemExit(main())
