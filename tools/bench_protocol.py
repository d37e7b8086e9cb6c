#!/usr/bin/env python3
"""Decode throughput of the pure-Python protocol codec, in frames/s, with headroom against 1 kHz.

Streams of SAMPLES frames (4 and 64 channels) are decoded several ways; each figure is the
median over ``--repeats`` runs. Peers measured in the same run:

* ``floor``: bytes.split + cobs.decode + crc_hqx only, no header or payload parsing; the cost
  every COBS/CRC-16 decoder in Python pays, so ``x floor`` is this codec's parsing overhead.
* ``decode_frame``: the pure framer called frame by frame on a buffer fed 4 kB reads (pymodbus
  style), without the stream decoder's split fast path.

A second table gives the decoder's throughput in MB/s on hostile input families (random bytes,
all zeros, no zeros, bad-CRC repeats, repeating short COBS prefixes, merged frames), fed in
64 KiB reads as the daemon reads; its worst case must stay above ``MIN_MB_S`` so that no single
read of line noise can hold the 1 kHz loop for more than a few ms.

Usage: ``.venv/bin/python tools/bench_protocol.py [--repeats 7] [--frames 20000] [--hostile-kib 256]
[--hostile-only] [--markdown] [-q]``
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

from firmware_protocol import MESSAGE_CLASSES, Frame, Samples, StreamDecoder, decode_frame, encode_frame
from psn_daemon.progress import progress, set_quiet
from psn_daemon.report_markdown import BENCHMARKS_PAGE, table, write_benchmark

RATE_HZ = 1000.0
"""Board rate the headroom is measured against, Hz."""

MIN_MB_S = 2.0
"""Least decode rate on any input family, MB/s: twice what a full-speed USB CDC link carries."""

READ = 65536
"""Bytes per feed() in the hostile-input table: the daemon's largest read."""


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


_KNOWN_TYPES = sorted(MESSAGE_CLASSES)


def hostile_inputs(size: int, seed: int = 3) -> dict[str, bytes]:
    """Input families of about ``size`` bytes each that stress resynchronisation and salvage."""
    rng = random.Random(seed)

    def fill(unit: bytes) -> bytes:
        return (unit * (size // len(unit) + 1))[:size]

    bad = bytearray(encode_frame(Samples(1000, (0, 1, 2, 3), (0, 15, 30, 45), (1, 2, 3, 4),
                                         (0, 0, 0, 0), (0, 0, 0, 0)), 7))
    bad[-2] ^= 0x40                                       # a CRC byte: COBS-valid, CRC-bad
    frames = make_stream(size // 39 + 1, 4).split(b"\x00")[:-1]
    merged = b"".join(b"".join(frames[i:i + 10]) + b"\x00" for i in range(0, len(frames), 10))
    nonzero = bytes(rng.randrange(1, 256) for _ in range(size))
    out = {
        "random bytes": rng.randbytes(size),
        "random bytes, 1 in 4 is 00": bytes(b if rng.random() < 0.75 else 0 for b in rng.randbytes(size)),
        "random frame-like headers, 00 every 399 B": b"".join(
            bytes(rng.choice((3, 4, rng.randrange(3, 256))) if k % 3 == 0 else 1 if k % 3 == 1
                  else rng.choice(_KNOWN_TYPES) for k in range(399)) + b"\x00"
            for _ in range(size // 400 + 1))[:size],
        "all zeros": bytes(size),
        "no zeros": nonzero,
        "no zeros, 00 every 399 B": b"".join(nonzero[i:i + 399] + b"\x00" for i in range(0, size, 400)),
        "bad-CRC repeats": fill(bytes(bad)),
        "merged frames, 9 of 10 delimiters lost": merged[:size],
    }
    for unit in (b"\x03\x01\x06", b"\x03\x01\x02", b"\x04\x01\x06\x06", b"\xff\x01\x06"):
        for seg in (16383, 399):     # one delimiter per 16 KiB (the daemon's read), or per frame
            block = (unit * (seg // len(unit) + 1))[:seg] + b"\x00"
            out[f"{unit.hex(' ')} repeated, 00 every {seg} B"] = fill(block)
    return out


def run_hostile(pieces: list[bytes]) -> int:
    """Decode hostile input; returns the bytes consumed (a CRC-valid alien frame is only counted)."""
    dec = StreamDecoder(raise_on_version_mismatch=False)
    for p in pieces:
        dec.feed(p)
    return dec.stats.bytes


def median_mb_s(pieces: list[bytes], repeats: int) -> tuple[float, float, float]:
    """Median, min and max MB/s of :func:`run_hostile` over ``repeats`` runs."""
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = run_hostile(pieces)
        rates.append(n / (time.perf_counter() - t0) / 1e6)
    return statistics.median(rates), min(rates), max(rates)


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
    ap.add_argument("--hostile-kib", type=int, default=256,
                    help="KiB of each hostile input family (fed in 64 KiB reads)")
    ap.add_argument("--hostile-only", action="store_true", help="only the hostile-input table")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    set_quiet(args.quiet)
    md_rows: list[tuple[str, ...]] = []
    hostile_rows, worst_mb_s, worst_name = hostile_table(args.hostile_kib * 1024, args.repeats)
    if args.hostile_only:
        return 0 if worst_mb_s >= MIN_MB_S else 1

    print(f"python {sys.version.split()[0]}, median of {args.repeats} runs, headroom = rate / {RATE_HZ:g} Hz")
    print(f"{'stream':<22}{'method':<30}{'frames/s':>12}{'headroom':>10}{'x floor':>9}")
    worst_4ch = float("inf")
    streams = ((4, args.frames), (64, max(1000, args.frames // 8)))
    # one bar over the figures (5 per stream), updated between the timed runs
    with progress(5 * len(streams), desc="bench_protocol streams", unit="figure") as bar:
        for n_channels, n_frames in streams:
            data = make_stream(n_frames, n_channels)
            faulty = make_stream(n_frames, n_channels, fault_rate=0.01, seed=2)
            frame_len = len(data) // n_frames
            floor = median_rate(lambda d=data: run_floor(d), n_frames, args.repeats)
            bar.update(1)
            label = f"{n_channels} ch ({frame_len} B/frame)"
            rows: list[tuple[str, float]] = [("floor: split+cobs+crc", floor)]
            for size in (4096, 64):
                pieces = chunks(data, size)
                rows.append((f"StreamDecoder, {size} B chunks",
                             median_rate(lambda p=pieces: run_stream(p), n_frames, args.repeats)))
                bar.update(1)
            pieces = chunks(faulty, 4096)
            rows.append(("StreamDecoder, 1 % bit flips", median_rate(
                lambda p=pieces: run_stream(p), int(n_frames * 0.98), args.repeats)))
            bar.update(1)
            pieces = chunks(data, 4096)
            rows.append(("decode_frame, 4096 B reads", median_rate(lambda p=pieces: run_framer(p), n_frames,
                                                                    args.repeats)))
            bar.update(1)
            for name, rate in rows:
                bar.write(f"{label:<22}{name:<30}{rate:>12,.0f}{rate / RATE_HZ:>9.0f}x{rate / floor:>9.2f}")
                md_rows.append((label, name, f"{rate:,.0f}", f"{rate / RATE_HZ:.0f}x", f"{rate / floor:.2f}"))
                if n_channels == 4 and name.startswith("StreamDecoder"):
                    worst_4ch = min(worst_4ch, rate)
    verdict = "meets" if worst_4ch >= 20 * RATE_HZ else "MISSES"
    summary = (f"4-channel StreamDecoder worst case: {worst_4ch / RATE_HZ:.0f}x headroom at 1 kHz "
               f"({verdict} the 20x target)")
    print(summary)
    hostile_summary = hostile_verdict(worst_mb_s, worst_name)
    if args.markdown is not None:
        body = (f"Decoded frames/s, median of {args.repeats} runs; headroom = rate / "
                f"{RATE_HZ:g} Hz; `x floor` = rate / the floor's rate in the same run.\n\n"
                + table(("stream", "method", "frames/s", "headroom", "x floor"), md_rows, "llrrr")
                + f"\n\n{summary}.\n\nHostile input, {args.hostile_kib} KiB per family fed in "
                f"{READ // 1024} KiB reads, MB/s (median, min-max of {args.repeats} runs):\n\n"
                + table(("input", "MB/s", "min-max"), hostile_rows, "lrr")
                + f"\n\n{hostile_summary}.")
        print(f"wrote {write_benchmark('bench_protocol', 'Protocol decode throughput', body, args.markdown)}")
    return 0 if worst_4ch >= 20 * RATE_HZ and worst_mb_s >= MIN_MB_S else 1


def hostile_verdict(worst: float, name: str) -> str:
    verdict = "meets" if worst >= MIN_MB_S else "MISSES"
    return f"hostile-input worst case: {worst:.2f} MB/s on {name} ({verdict} the {MIN_MB_S:g} MB/s target)"


def hostile_table(size: int, repeats: int) -> tuple[list[tuple[str, ...]], float, str]:
    """Print the MB/s of every hostile input family; return its rows and the worst case."""
    print(f"StreamDecoder on hostile input, {size // 1024} KiB per family in {READ // 1024} KiB "
          f"reads, median (min-max) of {repeats} runs")
    print(f"{'input':<40}{'MB/s':>10}{'min-max':>18}")
    rows: list[tuple[str, ...]] = []
    worst, worst_name = float("inf"), ""
    inputs = hostile_inputs(size)
    with progress(len(inputs), desc="bench_protocol hostile", unit="family") as bar:
        for name, data in inputs.items():
            med, lo, hi = median_mb_s(chunks(data, READ), repeats)
            bar.update(1)                        # between the timed runs of two families
            bar.write(f"{name:<40}{med:>10.2f}{f'{lo:.2f}-{hi:.2f}':>18}")
            rows.append((name, f"{med:.2f}", f"{lo:.2f}-{hi:.2f}"))
            if med < worst:
                worst, worst_name = med, name
    print(hostile_verdict(worst, worst_name))
    return rows, worst, worst_name


if __name__ == "__main__":
    raise SystemExit(main())
