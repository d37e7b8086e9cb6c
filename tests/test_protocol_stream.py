"""StreamDecoder robustness: chunking, random bytes, and injected line faults.

Each fault touches one frame's wire bytes (delimiter included). The decoder must return every
untouched frame, never a frame that was not sent, and account for the lost ones as sequence gaps.
"""

from __future__ import annotations

import random
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import Frame, Log, LogLevel, Samples, Status, StreamDecoder, encode_frame

Fault = Callable[[bytes, random.Random], tuple[bytes, bool]]


def make_frames(n: int, rng: random.Random, n_channels: int = 4, seq0: int = 0) -> list[Frame]:
    """A board-like stream: SAMPLES at 1 kHz with a STATUS or LOG now and then."""
    out = []
    for i in range(n):
        seq = (seq0 + i) & 0xFFFFFFFF
        if i % 97 == 50:
            msg: fp.Message = Status(i * 1000, 0, 0, 0, fp.BoardState.STREAMING, 1000, 2**n_channels - 1)
        elif i % 211 == 100:
            msg = Log(int(LogLevel.INFO), f"frame {i}")
        else:
            ch = tuple(range(n_channels))
            msg = Samples((i * 1000) & 0xFFFFFFFF, ch, tuple(40 * c for c in ch),
                          tuple(rng.getrandbits(12) for _ in ch), tuple(rng.randrange(4) for _ in ch),
                          tuple(rng.choice((0, 0, 0, 1, 2)) for _ in ch))
        out.append(Frame(seq, msg))
    return out


def wire_of(frames: list[Frame]) -> list[bytes]:
    return [encode_frame(f.msg, f.seq) for f in frames]


def bit_flip(w: bytes, rng: random.Random) -> tuple[bytes, bool]:
    """Flip one bit anywhere; the frame survives only if the bit was in its delimiter."""
    b = bytearray(w)
    i = rng.randrange(len(b))
    b[i] ^= 1 << rng.randrange(8)
    return bytes(b), i == len(w) - 1


def delimiter_flip(w: bytes, rng: random.Random) -> tuple[bytes, bool]:
    """Flip one bit of the 0x00 delimiter: this frame and the next merge; both must survive."""
    return w[:-1] + bytes([1 << rng.randrange(8)]), True


def drop_byte(w: bytes, rng: random.Random) -> tuple[bytes, bool]:
    i = rng.randrange(len(w))
    return w[:i] + w[i + 1:], i == len(w) - 1


def noise_burst(w: bytes, rng: random.Random) -> tuple[bytes, bool]:
    """Insert 1..32 random bytes; at offset 0 they run into the frame without damaging it."""
    i = rng.randrange(len(w))
    return w[:i] + bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 32))) + w[i:], i == 0


def truncate(w: bytes, rng: random.Random) -> tuple[bytes, bool]:
    """The sender reset mid-frame: the tail, delimiter included, never went out."""
    return w[:rng.randrange(1, len(w))], False


def truncate_keep_delimiter(w: bytes, rng: random.Random) -> tuple[bytes, bool]:
    return w[:rng.randrange(1, len(w) - 1)] + b"\x00", False


FAULTS: dict[str, Fault] = {"bit_flip": bit_flip, "delimiter_flip": delimiter_flip, "drop_byte": drop_byte,
                            "noise_burst": noise_burst, "truncate": truncate,
                            "truncate_keep_delimiter": truncate_keep_delimiter}


def feed_in_chunks(data: bytes, size: int | str,
                   dec: StreamDecoder | None = None) -> tuple[list[Frame], StreamDecoder]:
    """Feed ``data`` whole, halved, in fixed-size chunks, or in random sizes ("random")."""
    dec = dec or StreamDecoder()
    out: list[Frame] = []
    if size == "whole":
        out += dec.feed(data)
    elif size == "halves":
        out += dec.feed(data[:len(data) // 2])
        out += dec.feed(data[len(data) // 2:])
    elif size == "random":
        rng = random.Random(len(data))
        i = 0
        while i < len(data):
            k = rng.randint(1, 600)
            out += dec.feed(data[i:i + k])
            i += k
    else:
        assert isinstance(size, int)
        for i in range(0, len(data), size):
            out += dec.feed(data[i:i + size])
    return out, dec


CHUNKINGS: list[int | str] = ["whole", "halves", 1, 4096, "random"]


def check_survivors(sent: list[Frame], got: list[Frame], hit: set[int], dec: StreamDecoder) -> int:
    """Assert the decoder's contract for a faulted stream; return how many hit frames survived."""
    by_seq = {f.seq: f for f in sent}
    for f in got:
        assert by_seq.get(f.seq) == f, f"spurious or altered frame {f}"
    seqs = [f.seq for f in got]
    assert len(set(seqs)) == len(seqs), "a frame was returned twice"
    got_idx = {i for i, f in enumerate(sent) if f in got}
    untouched = set(range(len(sent))) - hit
    assert untouched <= got_idx, f"untouched frames lost: {sorted(untouched - got_idx)[:10]}"
    assert dec.stats.frames == len(got)
    lost = len(sent) - len(got)
    tail_lost = len(sent) - 1 - max(got_idx)  # frames after the last good one are not a gap yet
    assert dec.stats.lost_frames == lost - tail_lost
    if lost:
        assert dec.stats.garbage_bytes > 0
    return len(hit & got_idx)


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_each_fault_costs_only_the_frames_it_touched(fault: str) -> None:
    rng = random.Random(sorted(FAULTS).index(fault))
    sent = make_frames(1000, rng)
    wires = wire_of(sent)
    hit = set(rng.sample(range(1, len(sent) - 1), 10))  # 1 % of frames
    should_survive = set()
    for i in sorted(hit):
        wires[i], survives = FAULTS[fault](wires[i], rng)
        if survives:
            should_survive.add(i)
    data = b"".join(wires)
    expected = [f for i, f in enumerate(sent) if i not in hit or i in should_survive]
    results = {}
    for size in CHUNKINGS:
        got, dec = feed_in_chunks(data, size)
        assert check_survivors(sent, got, hit, dec) == len(should_survive)
        assert got == expected  # exactly: 990 untouched + the hit frames the fault left intact
        results[size] = (got, dec.stats.as_dict())
    first = results["whole"]
    assert all(r == first for r in results.values()), "result depends on chunking"


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("n_channels", [4, 64])
def test_one_percent_mixed_faults_keeps_999_of_1000_untouched_frames(seed: int, n_channels: int) -> None:
    rng = random.Random(seed)
    n = 1010 if n_channels == 4 else 400
    sent = make_frames(n, rng, n_channels, seq0=0xFFFFFFFF - n // 2)  # crosses the seq wrap
    wires = wire_of(sent)
    hit = set(rng.sample(range(len(sent)), n // 100))
    for i in hit:
        wires[i] = rng.choice(list(FAULTS.values()))(wires[i], rng)[0]
    got, dec = feed_in_chunks(b"".join(wires), 4096)
    got_set = set(got)
    untouched = [f for i, f in enumerate(sent) if i not in hit]
    kept = sum(f in got_set for f in untouched)
    assert kept >= 0.999 * len(untouched)
    assert kept == len(untouched)  # in practice none is lost; the bound above is the requirement
    assert dec.stats.crc_errors + dec.stats.cobs_errors + dec.stats.truncated >= 1


def test_whole_dropped_frames_are_counted_as_gaps() -> None:
    rng = random.Random(5)
    sent = make_frames(300, rng, seq0=0xFFFFFF00)
    keep = [f for i, f in enumerate(sent) if i % 50 != 7]
    got, dec = feed_in_chunks(b"".join(wire_of(keep)), "random")
    assert got == keep
    assert (dec.stats.seq_gaps, dec.stats.lost_frames) == (6, 6)
    assert dec.stats.garbage_bytes == 0 and dec.stats.crc_errors == 0


def test_merged_long_frames_survive_byte_at_a_time() -> None:
    """Two 64-channel frames whose delimiters were lost exceed the pending limit; the later ones survive."""
    rng = random.Random(9)
    sent = make_frames(6, rng, 64)
    wires = wire_of(sent)
    wires[1] = wires[1][:-1]
    wires[2] = wires[2][:-1]
    data = b"".join(wires)
    for size in (1, 7, "whole"):
        got, dec = feed_in_chunks(data, size)
        assert [sent[0], sent[3], sent[4], sent[5]] == [f for f in got if f.seq in (0, 3, 4, 5)]
        assert sent[3] in got
        assert dec.pending_bytes <= fp.MAX_ENCODED


@settings(max_examples=150, deadline=None)
@given(garbage=st.binary(max_size=3000), cuts=st.lists(st.integers(1, 500), max_size=20))
def test_random_bytes_never_raise_and_good_frames_after_them_decode(garbage: bytes, cuts: list[int]) -> None:
    sent = make_frames(20, random.Random(len(garbage)))
    data = garbage + b"".join(wire_of(sent))
    dec = StreamDecoder()
    got: list[Frame] = []
    pos = 0
    for k in [*cuts, len(data)]:
        chunk, pos = data[pos:pos + k], pos + k
        try:
            got += dec.feed(chunk)
        except fp.ProtocolVersionError as exc:  # a CRC-valid alien frame in the garbage (2**-16)
            got += exc.frames
            got += dec.feed(b"")
        assert dec.pending_bytes <= fp.MAX_ENCODED
    got += dec.feed(data[pos:])
    assert dec.stats.bytes == len(data)
    assert dec.stats.garbage_bytes <= len(garbage) + 1
    assert got[-20:] == sent


def test_long_garbage_without_delimiter_then_frames() -> None:
    sent = make_frames(30, random.Random(1))
    data = b"\x55" * 5000 + b"".join(wire_of(sent))
    for size in (1, 4096, "whole"):
        got, dec = feed_in_chunks(data, size)
        assert got == sent
        assert dec.stats.garbage_bytes == 5000
        assert dec.stats.recovered == 1  # the first frame was glued to the garbage


def test_reset_drops_pending_bytes() -> None:
    w = encode_frame(fp.Ping(1), 1)
    dec = StreamDecoder()
    assert dec.feed(w[:5]) == []
    assert dec.pending_bytes == 5
    dec.reset()
    assert dec.pending_bytes == 0
    assert dec.feed(w) == [Frame(1, fp.Ping(1))]
