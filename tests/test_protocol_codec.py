"""Python codec: round trips (hypothesis), shared vectors, encoder errors, pure framer, helpers."""

from __future__ import annotations

import binascii
import dataclasses
import struct
from pathlib import Path

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import (
    Ack,
    BoardState,
    ChannelFlag,
    EncodeError,
    ErrorCode,
    Frame,
    GetInfo,
    Info,
    Log,
    MsgType,
    Nack,
    Ping,
    ProtocolVersionError,
    Samples,
    SeqTracker,
    SetGain,
    SimTruth,
    Start,
    Status,
    Stop,
    StreamDecoder,
    TimestampUnwrapper,
    decode_frame,
    encode_frame,
)
from firmware_protocol.testvectors import (
    build_vectors,
    craft_frame,
    dumps,
    load_vectors,
    message_from,
    vectors_path,
)

u8, u16, u32, u64 = (st.integers(0, 2**b - 1) for b in (8, 16, 32, 64))
f32_pos = st.floats(min_value=0.125, max_value=1048576.0, width=32)
f64 = st.floats(allow_nan=False, allow_infinity=True)


@st.composite
def samples(draw: st.DrawFn, n: int | None = None) -> Samples:
    k = draw(st.integers(1, 64)) if n is None else n
    ch = tuple(sorted(draw(st.sets(st.integers(0, 63), min_size=k, max_size=k))))
    return Samples(draw(u32), ch, tuple(draw(st.lists(u16, min_size=k, max_size=k))),
                   tuple(draw(st.lists(u16, min_size=k, max_size=k))),
                   tuple(draw(st.lists(st.integers(0, 15), min_size=k, max_size=k))),
                   tuple(draw(st.lists(st.integers(0, 3), min_size=k, max_size=k))))


infos = st.builds(Info, st.just(1), st.tuples(u8, u8, u8), u32, st.integers(1, 64), st.integers(1, 16), u16,
                  f32_pos, st.lists(f32_pos, min_size=1, max_size=16).map(tuple), st.booleans())
statuses = st.builds(Status, u64, u32, u32, u32, st.sampled_from(BoardState), u16, u64)
acks = st.builds(Ack, u8, u32, u32)
nacks = st.builds(Nack, u8, u32, st.sampled_from([c for c in ErrorCode if c != ErrorCode.OK]), u32)
logs = st.builds(Log, u8, st.text(max_size=60))
truths = st.builds(SimTruth, u32, f64, f64, f64, f64, f64)
commands = st.one_of(
    st.just(GetInfo()), st.just(Stop()), st.builds(Ping, u32),
    st.builds(Start, st.integers(1, 65535), st.integers(1, 2**64 - 1), st.booleans(), st.integers(0, 15)),
    st.builds(SetGain, st.one_of(st.integers(0, 63), st.just(0xFF)),
              st.one_of(st.none(), st.integers(0, 15))),
)
messages = st.one_of(samples(), infos, statuses, acks, nacks, logs, truths, commands)


@settings(max_examples=300, deadline=None)
@given(msg=messages, seq=u32)
def test_every_message_round_trips_through_payload_frame_and_stream(msg: fp.Message, seq: int) -> None:
    assert type(msg).decode(msg.encode()) == msg
    wire = encode_frame(msg, seq)
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    assert len(wire) <= fp.MAX_WIRE
    assert decode_frame(wire) == (len(wire), Frame(seq, msg))
    dec = StreamDecoder()
    assert dec.feed(wire) == [Frame(seq, msg)]
    assert dec.stats.frames == 1 and dec.stats.garbage_bytes == 0


def test_all_twelve_message_types_are_covered() -> None:
    assert set(fp.MESSAGE_CLASSES) == {int(t) for t in MsgType}
    assert {v["type"] for v in load_vectors() if v["kind"] == "message"} == {t.name for t in MsgType}


def test_crc_is_ccitt_false() -> None:
    assert binascii.crc_hqx(b"123456789", fp.CRC_INIT) == 0x29B1


def test_ping_frame_matches_the_spec_worked_example() -> None:
    """Built by hand from PROTOCOL.md, independent of the codec."""
    raw = bytes([0x01, 0x85]) + (41).to_bytes(4, "little") + bytes.fromhex("efbeadde")
    raw += binascii.crc_hqx(raw, 0xFFFF).to_bytes(2, "big")
    assert fp.encode_raw(Ping(0xDEADBEEF), 41) == raw
    assert encode_frame(Ping(0xDEADBEEF), 41) == cobs.encode(raw) + b"\x00"
    assert raw[-2:] == b"\x90\x08"
    # COBS by hand: [01 85 29] 00 -> 04 01 85 29; 00 -> 01; 00 -> 01; [ef be ad de 90 08] -> 07 ...
    assert encode_frame(Ping(0xDEADBEEF), 41).hex() == "04018529010107efbeadde900800"


MESSAGE_VECTORS = [v for v in load_vectors() if v["kind"] == "message"]
BAD_VECTORS = [v for v in load_vectors() if v["kind"] == "bad"]


@pytest.mark.parametrize("vec", MESSAGE_VECTORS, ids=lambda v: v["name"])
def test_python_matches_shared_vectors(vec: dict) -> None:
    msg = message_from(vec["type"], vec["fields"])
    wire = bytes.fromhex(vec["wire_hex"])
    assert encode_frame(msg, vec["seq"]) == wire
    assert decode_frame(wire) == (len(wire), Frame(vec["seq"], msg))


@pytest.mark.parametrize("vec", BAD_VECTORS, ids=lambda v: v["name"])
def test_python_refuses_bad_vectors_with_the_named_reason(vec: dict) -> None:
    wire = bytes.fromhex(vec["wire_hex"])
    used, res = decode_frame(wire)
    assert used == len(wire)
    assert type(res).__name__ == vec["python"]
    assert isinstance(res, fp.FrameError) and str(res)


def test_vectors_file_is_frozen() -> None:
    """A codec change that alters any byte must fail here, not rewrite the vectors silently."""
    assert vectors_path().read_text(encoding="utf-8") == dumps(build_vectors())


@pytest.mark.parametrize(("msg", "needle"), [
    (Samples(0, (0, 1), (0,), (0, 0), (0, 0), (0, 0)), "offsets_us"),
    (Samples(0, (1, 1), (0, 0), (0, 0), (0, 0), (0, 0)), "ascending"),
    (Samples(0, (64,), (0,), (0,), (0,), (0,)), "ascending"),
    (Samples(0, (0,), (0,), (70000,), (0,), (0,)), "counts"),
    (Samples(0, (0,), (0,), (0,), (16,), (0,)), "gain_idx"),
    (Samples(0, (0,), (0,), (0,), (0,), (4,)), "flags"),
    (Samples(2**32, (0,), (0,), (0,), (0,), (0,)), "t_us"),
    (Samples(0, (), (), (), (), ()), "channels"),
    (Info(1, (1, 2), 0, 4, 12, 1000, 3300.0, (1.0,)), "firmware_version"),
    (Info(1, (1, 2, 3), 0, 4, 12, 1000, 3300.0, ()), "gains"),
    (Info(1, (1, 2, 3), 0, 4, 12, 1000, 3300.0, (1.0,) * 17), "gains"),
    (Info(1, (1, 2, 3), 0, 65, 12, 1000, 3300.0, (1.0,)), "n_channels"),
    (Info(1, (1, 2, 3), 0, 4, 17, 1000, 3300.0, (1.0,)), "adc_bits"),
    (Info(1, (1, 2, 3), 0, 4, 12, 1000, 3300.0, (0.0,)), "positive"),
    (Status(-1, 0, 0, 0, BoardState.IDLE, 0, 0), "uptime_us"),
    (Nack(0x82, 1, ErrorCode.OK), "OK"),
    (Ack(0x82, 2**32), "cmd_seq"),
    (Log(20, "x" * 241), "240"),
    (Log(20, "µ" * 121), "240"),
    (Start(0, 0xF), "rate_hz"),
    (Start(1000, 0), "channel_mask"),
    (Start(1000, 2**64), "channel_mask"),
    (Start(1000, 1, False, 16), "fixed_gain_idx"),
    (SetGain(64, 1), "channel"),
    (SetGain(0, 16), "gain_idx"),
    (Ping(-1), "token"),
])
def test_encoder_rejects_bad_fields_with_a_clear_error(msg: fp.Message, needle: str) -> None:
    with pytest.raises(EncodeError, match=needle) as info:
        encode_frame(msg, 0)
    assert isinstance(info.value, ValueError)


def test_encode_frame_checks_seq_and_message_type() -> None:
    with pytest.raises(EncodeError, match="seq"):
        encode_frame(Ping(1), 2**32)
    with pytest.raises(EncodeError, match="not a protocol message"):
        encode_frame("hello", 0)  # type: ignore[arg-type]


def test_log_at_240_bytes_and_bad_utf8_from_the_board() -> None:
    assert Log.decode(Log(30, "é" * 120).encode()).text == "é" * 120
    assert Log.decode(b"\x1e" + "é".encode()[:1] + b"ok").text == "\ufffdok"


def test_decode_frame_needs_more_skips_idle_and_bounds_garbage() -> None:
    wire = encode_frame(Ping(5), 1)
    assert decode_frame(wire[:-1]) == (0, None)
    assert decode_frame(b"\x00\x00\x00" + wire) == (3, None)
    used, res = decode_frame(b"\x01" * (fp.MAX_ENCODED + 10))
    assert (used, type(res)) == (10, fp.OversizeError)


def test_decode_frame_splits_a_segment_that_lost_its_delimiter() -> None:
    a, b = encode_frame(Ping(1), 1), encode_frame(Ping(2), 2)
    buf = a[:-1] + b"\x5a" + b  # delimiter of a corrupted into 0x5A
    got: list = []
    while buf:
        used, res = decode_frame(buf)
        assert used > 0
        got.append(res)
        buf = buf[used:]
    frames = [r for r in got if isinstance(r, Frame)]
    assert frames == [Frame(1, Ping(1)), Frame(2, Ping(2))]
    assert sum(isinstance(r, fp.FrameError) for r in got) == 1


def test_decode_frame_reports_unknown_type_and_malformed_payload() -> None:
    _, res = decode_frame(craft_frame(1, 0x42, 77, b"abc"))
    assert isinstance(res, fp.UnknownTypeError) and (res.msg_type, res.seq) == (0x42, 77)
    _, res = decode_frame(craft_frame(1, int(MsgType.SAMPLES), 78, b"\x00" * 4 + b"\x02" + b"\x00" * 6))
    assert isinstance(res, fp.MalformedError) and res.seq == 78 and "N=2" in str(res)


def test_a_run_of_foreign_version_frames_raises_and_the_decoder_carries_on() -> None:
    good = [encode_frame(Ping(i), i) for i in range(4)]
    aliens = [encode_frame(Ping(99), 20 + k, version=2) for k in range(fp.VERSION_RUN)]
    dec = StreamDecoder()
    with pytest.raises(ProtocolVersionError) as info:
        dec.feed(good[0] + good[1] + b"".join(aliens) + good[2] + good[3])
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.got, err.expected, err.msg_type, err.seq) == (2, 1, int(MsgType.PING), 22)
    assert [f.seq for f in err.frames] == [0, 1]
    assert "version 2" in str(err)
    assert [f.seq for f in dec.feed(b"")] == [2, 3]  # buffered frames after the alien ones
    assert dec.stats.version_mismatches == fp.VERSION_RUN
    # The aliens' seqs never entered the tracker: 0, 1, 2, 3 is no gap and no reset.
    assert dec.stats.frames == 4 and (dec.stats.seq_gaps, dec.stats.seq_resets) == (0, 0)
    quiet = StreamDecoder(raise_on_version_mismatch=False)
    assert [f.seq for f in quiet.feed(good[0] + b"".join(aliens) + good[3])] == [0, 3]
    assert quiet.stats.version_mismatches == fp.VERSION_RUN


def test_a_lone_foreign_version_frame_is_noise() -> None:
    """Two foreign frames, a good one, two more: never VERSION_RUN in a row, so never raised."""
    alien = [encode_frame(Status(k, 0, 0, 0, fp.BoardState.IDLE, 0, 1), 50 + k, version=2) for k in range(4)]
    dec = StreamDecoder()
    got = dec.feed(alien[0] + alien[1] + encode_frame(Ping(1), 1) + alien[2] + alien[3]
                   + encode_frame(Ping(2), 2))
    assert got == [Frame(1, Ping(1)), Frame(2, Ping(2))]
    assert dec.stats.version_mismatches == 4 and dec.stats.seq_gaps == 0


def test_line_noise_that_passes_the_crc_as_another_version_costs_nothing() -> None:
    """Three noise bytes glued to a PING pass the CRC and read as version 210 of type 0x8E."""
    dec = StreamDecoder()
    assert dec.feed(bytes.fromhex("03d28e") + encode_frame(Ping(0xDEADBEEF), 41)) == [
        Frame(41, Ping(0xDEADBEEF))]
    assert dec.stats.version_mismatches == 1 and dec.stats.garbage_bytes == 3
    assert dec.seq.last == 41                          # no phantom seq from the noise
    assert dec.feed(encode_frame(Ping(1), 42))[0].event == fp.SeqEvent.NEXT


def test_a_foreign_info_that_names_its_version_is_a_fact_at_once() -> None:
    info = message_from("INFO", next(v for v in load_vectors() if v["name"] == "info_psn4")["fields"])
    assert isinstance(info, Info)
    alien = encode_frame(dataclasses.replace(info, protocol_version=2), 5, version=2)
    with pytest.raises(ProtocolVersionError, match="version 2"):
        StreamDecoder().feed(alien)
    # An INFO whose payload disagrees with its header is not the board speaking: noise.
    odd = encode_frame(info, 5, version=2)
    assert StreamDecoder().feed(odd) == []


def test_unknown_types_are_counted_and_keep_the_sequence() -> None:
    dec = StreamDecoder()
    out = dec.feed(encode_frame(Ping(0), 10) + craft_frame(1, 0x42, 11, b"") + encode_frame(Stop(), 12))
    assert [f.seq for f in out] == [10, 12]
    assert dec.stats.unknown_types == 1 and dec.stats.seq_gaps == 0 and dec.stats.garbage_bytes == 0


def test_seq_tracker_is_wrap_safe() -> None:
    t = SeqTracker()
    E = fp.SeqEvent
    assert [t.update(s, b"%d" % s) for s in (0xFFFFFFFE, 0xFFFFFFFF, 0, 1, 5, 6)] == [
        E.NEXT, E.NEXT, E.NEXT, E.NEXT, E.GAP, E.NEXT]
    assert (t.gaps, t.lost) == (1, 3)
    assert t.update(5, b"5") == E.DUPLICATE and t.duplicates == 1        # same seq, same bytes
    assert t.update(5, b"other") == E.OUT_OF_ORDER and t.out_of_order == 1
    assert t.update(2, b"2") == E.OUT_OF_ORDER                            # behind: not a reset
    assert t.update(0, b"0") == E.RESET and t.resets == 1                # restarts at 0 (§3)
    assert t.update(3, b"3", restarted=True) == E.RESET and t.resets == 2  # a STATUS said so
    t.reset()
    assert t.update(1000) == E.NEXT


def test_a_replayed_older_frame_is_out_of_order_not_a_reset() -> None:
    seqs = [100, 101, 102, 103, 101, 104, 105]
    replay = encode_frame(Ping(7), 101)                   # different bytes from the first 101
    wires = [encode_frame(Ping(s), s) for s in seqs]
    wires[4] = replay
    dec = StreamDecoder()
    got = dec.feed(b"".join(wires))
    assert [f.seq for f in got] == [100, 101, 102, 103, 104, 105]
    st = dec.stats
    assert (st.out_of_order, st.duplicates, st.seq_resets, st.seq_gaps, st.lost_frames) == (1, 0, 0, 0, 0)
    assert all(f.event == fp.SeqEvent.NEXT for f in got)
    dup = StreamDecoder()
    assert [f.seq for f in dup.feed(b"".join(encode_frame(Ping(s), s) for s in seqs))] == [
        100, 101, 102, 103, 104, 105]
    assert (dup.stats.duplicates, dup.stats.out_of_order, dup.stats.seq_resets) == (1, 0, 0)


def test_a_run_of_frames_counting_from_elsewhere_resyncs_the_tracker() -> None:
    """The seq-0 frame of a board reset was lost: its next frames count up from 1, behind the
    last seq; after RESYNC_RUN of them the tracker takes their count."""
    dec = StreamDecoder()
    before = [encode_frame(Ping(s), s) for s in range(500, 505)]
    after = [encode_frame(Ping(s), s) for s in range(1, 10)]
    got = dec.feed(b"".join(before + after))
    run = SeqTracker.RESYNC_RUN
    assert [f.seq for f in got] == [*range(500, 505), *range(run, 10)]
    assert got[5].event == fp.SeqEvent.RESYNC
    assert (dec.stats.seq_resyncs, dec.stats.out_of_order, dec.stats.seq_gaps) == (1, run - 1, 0)


def test_a_status_whose_uptime_went_back_is_a_reset() -> None:
    def status(up: int) -> Status:
        return Status(up, 0, 0, 0, fp.BoardState.IDLE, 0, 1)

    dec = StreamDecoder()
    dec.feed(encode_frame(status(5_000_000), 700) + encode_frame(Ping(1), 701))
    (fr,) = dec.feed(encode_frame(status(20_000), 3))      # seq 0..2 lost in the reboot
    assert fr.event == fp.SeqEvent.RESET and dec.stats.seq_resets == 1
    assert dec.stats.out_of_order == 0


def test_stream_counts_gaps_across_the_wrap() -> None:
    seqs = [0xFFFFFFFD, 0xFFFFFFFE, 1, 2, 6]  # missing 0xFFFFFFFF, 0, then 3, 4, 5
    dec = StreamDecoder()
    out = dec.feed(b"".join(encode_frame(Ping(s), s) for s in seqs))
    assert len(out) == 5
    assert (dec.stats.seq_gaps, dec.stats.lost_frames) == (2, 5)
    dec.reset_sequence()
    dec.feed(encode_frame(Ping(0), 0))
    assert (dec.stats.seq_gaps, dec.stats.seq_resets) == (2, 0)


def test_timestamp_unwrapper_crosses_the_u32_wrap() -> None:
    u = TimestampUnwrapper()
    t0 = 2**32 - 1500
    got = [u.unwrap((t0 + k * 1000) % 2**32) for k in range(5)]
    assert got == [t0 + k * 1000 for k in range(5)]
    assert u.unwrap((t0 + 3500) % 2**32) == t0 + 3500  # small step back: not a wrap
    long_run = TimestampUnwrapper()
    total = [long_run.unwrap((k * 2**30) % 2**32) for k in range(10)]
    assert total == [k * 2**30 for k in range(10)]
    assert got[-1] * fp.US_TO_S == pytest.approx((t0 + 4000) / 1e6)


def test_info_converts_counts_to_mv() -> None:
    info = message_from("INFO", next(v for v in load_vectors() if v["name"] == "info_psn4")["fields"])
    assert isinstance(info, Info)
    assert info.count_to_mv(2048, 1) == pytest.approx(2048 * 3300.0 / 4096 / 4.0)


def test_samples_flags_are_channel_flags() -> None:
    s = Samples.decode(Samples(1, (0, 1), (0, 5), (1, 2), (3, 4), (1, 3)).encode())
    assert ChannelFlag(s.flags[1]) == ChannelFlag.SATURATED | ChannelFlag.AMBIENT_OVERLOAD
    assert s.gain_idx == (3, 4)


def test_float_fields_round_to_wire_width() -> None:
    info = Info(1, (1, 0, 0), 1, 4, 12, 1000, 0.1, (0.1,))
    back = Info.decode(info.encode())
    assert back.gains[0] == struct.unpack("<f", struct.pack("<f", 0.1))[0]
    assert SimTruth.decode(SimTruth(1, 0.1, 0.2, 0.3, 0.4, 0.5).encode()).q1 == 0.1


def test_spec_worked_examples_are_the_real_bytes() -> None:
    """Every worked example in PROTOCOL.md must be byte-identical to the shared vector."""
    import re

    doc = (Path(fp.__file__).parent / "PROTOCOL.md").read_text(encoding="utf-8")
    hex_stream = "".join(re.findall(r"(?<![0-9A-Za-z])[0-9a-f]{2}(?![0-9A-Za-z])", doc))
    wires = {v["name"]: v["wire_hex"] for v in load_vectors()}
    for name in ("ping", "ack_ping", "samples_4ch", "start_auto", "nack_version", "get_info", "stop",
                 "bad_cobs", "bad_too_short", "bad_version_ping"):
        assert wires[name] in hex_stream, f"PROTOCOL.md example for {name} differs from the vector"


def test_spec_names_every_type_and_error_code() -> None:
    doc = (Path(fp.__file__).parent / "PROTOCOL.md").read_text(encoding="utf-8")
    for name in [t.name for t in MsgType] + [c.name for c in ErrorCode]:
        assert name in doc, name


@pytest.mark.parametrize(("payload", "needle"), [
    (Samples(0, (1, 2), (0,) * 2, (0,) * 2, (0,) * 2, (0,) * 2).encode()[:5] + b"\x02\x01" + b"\x00" * 10,
     "ascending"),
    (Samples(0, (1,), (0,), (0,), (0,), (0,)).encode()[:5] + b"\x40" + b"\x00" * 5, "ascending"),
    (Samples(0, (1,), (0,), (0,), (0,), (0,)).encode() + b"\x00", "must be"),
])
def test_samples_decode_refuses_bad_payloads(payload: bytes, needle: str) -> None:
    with pytest.raises(fp.MalformedError, match=needle):
        Samples.decode(payload)


def test_samples_reserved_bits_are_ignored_on_receipt() -> None:
    payload = bytearray(Samples(0, (1,), (0,), (0,), (5,), (1,)).encode())
    payload[-1] |= 0xC0
    s = Samples.decode(bytes(payload))
    assert (s.gain_idx, s.flags) == ((5,), (1,))


@pytest.mark.parametrize("field", ["n_channels", "adc_bits", "gain"])
def test_info_decode_refuses_values_the_host_cannot_convert_with(field: str) -> None:
    good = bytearray(Info(1, (1, 0, 0), 1, 4, 12, 1000, 3300.0, (1.0, 2.0)).encode())
    if field == "n_channels":
        good[8] = 0
    elif field == "adc_bits":
        good[9] = 17
    else:
        good[-4:] = struct.pack("<f", 0.0)
    with pytest.raises(fp.MalformedError, match="INFO out of range"):
        Info.decode(bytes(good))


@given(st.integers(0, 0xFFFFFFFF), st.integers(0, 0xFFFFFFFF))
def test_wrap_delta_is_the_short_way_round_between_u32_counters(a: int, b: int) -> None:
    # The loop (non-SAMPLES board times) and the rerun logger (truth) place a u32 time next to
    # the last unwrapped one with it; both must land on the raw value, by the shorter way.
    from firmware_protocol.stream import wrap_delta

    d = wrap_delta(a, b)
    assert -(1 << 31) <= d < (1 << 31)
    assert (b + d) % (1 << 32) == a
    assert wrap_delta(a, b + (1 << 32) * 3) == d              # an unwrapped b: the same
