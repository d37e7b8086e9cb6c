"""The stream decoder under hostile input: bounded work, salvage that never costs an intact frame
or invents one, frames nested in a LOG's text, and mutated streams fed in random chunks."""

from __future__ import annotations

import random
import time

from hypothesis import given, settings
from hypothesis import strategies as st
from test_protocol_stream import make_frames, wire_of

import firmware_protocol as fp
from firmware_protocol import Ack, Frame, Log, Ping, SetGain, Start, StreamDecoder, encode_frame


def _best_time(fn: object, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - t0)
    return best


def test_repeating_cobs_prefixes_decode_about_as_fast_as_clean_frames() -> None:
    """The 16 KiB read of ``03 01 06`` repeated took about 1 s to decode, some 1000 times the
    time of as many bytes of clean frames. Its time per byte must stay within a small multiple
    of clean frames' (a ratio measured in the same test, not an absolute time)."""
    hostile = [(unit * 5461)[:16383] + b"\x00" for unit in (b"\x03\x01\x06", b"\x03\x01\x02")]
    hostile.append(((b"\x03\x01\x06" * 133)[:399] + b"\x00") * 41)  # a delimiter per 399 B
    clean = b"".join(wire_of(make_frames(430, random.Random(1))))[:16384]

    def decode_clean() -> None:
        StreamDecoder().feed(clean)

    t_clean = _best_time(decode_clean) / len(clean)
    for data in hostile:
        dec = StreamDecoder()
        t = _best_time(lambda d=data, dec=dec: dec.feed(d)) / len(data)
        assert t < 25 * t_clean, f"{t / t_clean:.0f}x the time per byte of clean frames"
    # The reproducer itself: nothing in it, and it is all accounted as garbage.
    dec = StreamDecoder()
    assert dec.feed(hostile[0]) == []
    assert dec.stats.garbage_bytes == 16383 and dec.stats.oversize == 1


def test_salvage_prefers_the_frame_that_ends_at_the_delimiter() -> None:
    """A cut GET_INFO borrows the first byte of the SET_GAIN behind it and passes the CRC; the
    intact SET_GAIN, which ends at the delimiter, must win."""
    dec = StreamDecoder()
    got = dec.feed(bytes.fromhex("0501816d020103cd") + bytes.fromhex("0501846e0201053d02d46100"))
    assert got == [Frame(622, SetGain(61, 2))]


def test_salvage_returns_no_phantom_built_from_two_frames() -> None:
    """A cut SET_GAIN plus bytes of the START behind it collide into SetGain(55, gain_idx=5),
    never sent; the START 2664 must come out, the phantom not."""
    got = StreamDecoder().feed(bytes.fromhex("050184670a010537")
                               + bytes.fromhex("050182680a010f450641907eb2827607ea010fc19f00"))
    assert [f.seq for f in got] == [2664] and isinstance(got[0].msg, Start)


def _ascii_ack() -> bytes:
    """Wire bytes (no delimiter) of an ACK that are all ASCII, so a LOG's text can quote them."""
    for seq in range(1, 1 << 20):
        w = encode_frame(Ack(0x05, seq, 7), seq)[:-1]
        if max(w) < 0x80:
            return w
    raise AssertionError("no ASCII ACK found")


def test_a_frame_quoted_in_a_damaged_logs_text_is_not_delivered() -> None:
    quoted = _ascii_ack()
    log_wire = bytearray(encode_frame(Log(20, "rx " + quoted.decode("ascii") + " done"), 300))
    log_wire[-4] ^= 0x01                 # damage the LOG's text after the quoted frame
    after = encode_frame(Ping(1), 301)
    dec = StreamDecoder()
    got = dec.feed(bytes(log_wire) + after)
    assert got == [Frame(301, Ping(1))]
    assert dec.stats.crc_errors == 1 and dec.stats.recovered == 0
    # Lost delimiter between the damaged LOG and the next frame: still nothing from the text.
    got = StreamDecoder().feed(bytes(log_wire[:-1]) + after)
    assert got == [Frame(301, Ping(1))]


# -- mutated streams ---------------------------------------------------------------------------

KINDS = ("bit_flip", "burst", "drop_byte", "insert_byte", "truncate", "splice",
         "insert_delimiter", "remove_delimiter", "garbage", "duplicate")


def mutate(wires: list[bytes], rng: random.Random, kind: str, i: int) -> set[int]:
    """Apply one mutation of ``kind`` at frame ``i`` in place; return the frames it touched."""
    w = wires[i]
    if kind == "bit_flip":
        b = bytearray(w)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        wires[i] = bytes(b)
    elif kind == "burst":
        k = rng.randrange(len(w) - 1)
        m = rng.randint(2, 16)
        wires[i] = w[:k] + rng.randbytes(m) + w[k + m:]
    elif kind == "drop_byte":
        k = rng.randrange(len(w))
        wires[i] = w[:k] + w[k + 1:]
    elif kind == "insert_byte":
        k = rng.randrange(1, len(w))
        wires[i] = w[:k] + bytes([rng.randrange(256)]) + w[k:]
    elif kind == "truncate":
        wires[i] = w[:rng.randrange(1, len(w))]
    elif kind == "splice":                  # the head of this frame, the tail of an older one
        old = wires[rng.randrange(i)] if i else w
        k = rng.randrange(1, len(w))
        wires[i] = w[:k] + old[min(k, len(old) - 1):]
    elif kind == "insert_delimiter":
        k = rng.randrange(1, len(w) - 1)
        wires[i] = w[:k] + b"\x00" + w[k:]
    elif kind == "remove_delimiter":
        wires[i] = w[:-1]
    elif kind == "garbage":                 # between frames: touches none
        wires[i] = w + rng.randbytes(rng.randint(1, 64))
        return set()
    elif kind == "duplicate":               # the same frame again: touches none
        wires[i] = w + w
        return set()
    return {i}


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kinds=st.lists(st.sampled_from(KINDS), min_size=1, max_size=6),
       n_channels=st.sampled_from([4, 64]))
def test_mutated_streams_in_random_chunks_keep_every_untouched_frame(
        seed: int, kinds: list[str], n_channels: int) -> None:
    rng = random.Random(seed)
    sent = make_frames(80 if n_channels == 4 else 30, rng, n_channels, seq0=rng.getrandbits(32))
    wires = wire_of(sent)
    spots = rng.sample(range(1, len(sent) - 1), len(kinds))
    touched: set[int] = set()
    for kind, i in zip(kinds, spots, strict=True):
        touched |= mutate(wires, rng, kind, i)
    data = b"".join(wires)
    dec = StreamDecoder(raise_on_version_mismatch=False)
    got: list[Frame] = []
    pos = 0
    while pos < len(data):
        k = rng.randint(1, 4096)
        got += dec.feed(data[pos:pos + k])
        pos += k
    by_seq = {f.seq: f for f in sent}
    for f in got:                           # 0 false accepts: only frames that were sent
        assert by_seq.get(f.seq) == f, f"spurious or altered frame {f}"
    order = [f.seq for f in got]
    assert len(set(order)) == len(order), "a frame was returned twice"
    index = {f.seq: i for i, f in enumerate(sent)}
    got_idx = [index[s] for s in order]
    assert got_idx == sorted(got_idx), "frames out of order"
    untouched = set(range(len(sent))) - touched
    assert untouched <= set(got_idx), f"untouched frames lost: {sorted(untouched - set(got_idx))}"
    # Every loss between the first and the last frame delivered is counted as a seq gap.
    missing = (got_idx[-1] - got_idx[0] + 1) - len(got_idx)
    assert dec.stats.lost_frames == missing
    assert dec.stats.frames == len(got)
    assert dec.stats.seq_resets == 0 and dec.stats.seq_resyncs == 0
    if "duplicate" in kinds:
        assert dec.stats.duplicates >= 1


def test_a_reset_board_restarts_at_zero_and_is_taken() -> None:
    dec = StreamDecoder()
    dec.feed(b"".join(encode_frame(Ping(s), s) for s in range(900, 905)))
    (fr,) = dec.feed(encode_frame(fp.Log(20, "boot #2"), 0))
    assert fr.event == fp.SeqEvent.RESET and dec.stats.seq_resets == 1
