"""The firmware-side C codec (firmware_protocol/c) against the shared vectors and the Python codec.

The C is compiled with the system gcc into a temporary directory together with
``c/test_harness.c``, a line-oriented stdin/stdout driver. Skipped only when gcc is absent.
"""

from __future__ import annotations

import random
import shutil
import struct
import subprocess
from pathlib import Path

import pytest

from firmware_protocol import (
    ALL_CHANNELS,
    Ack,
    BoardState,
    ErrorCode,
    GetInfo,
    Info,
    Log,
    Message,
    MsgType,
    Nack,
    Ping,
    Samples,
    SetGain,
    SimTruth,
    Start,
    Status,
    Stop,
    encode_frame,
)
from firmware_protocol.testvectors import load_vectors, message_from

C_DIR = Path(__file__).resolve().parent.parent / "firmware_protocol" / "c"
GCC = shutil.which("gcc")
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror"]

pytestmark = pytest.mark.skipif(GCC is None, reason="gcc not found on PATH; cannot compile the C codec")


def _f32(x: float) -> int:
    return struct.unpack("<I", struct.pack("<f", x))[0]


def _f64(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build the harness with gcc -std=c99 -Wall -Wextra -Werror (plus -pedantic)."""
    exe = tmp_path_factory.mktemp("psn_c") / "psn_harness"
    cmd = [GCC, *STRICT, "-pedantic", "-O2", "-I", str(C_DIR), "-o", str(exe),
           str(C_DIR / "psn_proto.c"), str(C_DIR / "test_harness.c")]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 0, f"gcc failed:\n{res.stderr}"
    return exe


def run(harness: Path, lines: list[str]) -> list[str]:
    """Send requests, one per line; return the harness's answer lines."""
    res = subprocess.run([str(harness)], input="\n".join(lines) + "\n", capture_output=True, text=True,
                         check=True, timeout=60)
    return res.stdout.splitlines()


def request(msg: Message, seq: int) -> str:
    """Harness request that makes the C codec encode ``msg`` (board-to-host messages only)."""
    if isinstance(msg, Info):
        fw = msg.firmware_version
        gains = " ".join(str(_f32(g)) for g in msg.gains)
        return (f"INFO {seq} {fw[0]} {fw[1]} {fw[2]} {msg.board_id} {msg.n_channels} {msg.adc_bits} "
                f"{msg.max_rate_hz} {_f32(msg.full_scale_mv)} {int(msg.simulated)} {len(msg.gains)} {gains}")
    if isinstance(msg, Samples):
        arrays = (msg.channels, msg.offsets_us, msg.counts, msg.gain_idx, msg.flags)
        return f"SAMPLES {seq} {msg.t_us} {len(msg.channels)} " + " ".join(
            " ".join(map(str, a)) for a in arrays)
    if isinstance(msg, Status):
        return (f"STATUS {seq} {msg.uptime_us} {msg.overruns} {msg.dropped_tx} {msg.rx_errors} "
                f"{int(msg.state)} {msg.rate_hz} {msg.channel_mask}")
    if isinstance(msg, Ack):
        return f"ACK {seq} {msg.cmd_type} {msg.cmd_seq} {msg.detail}"
    if isinstance(msg, Nack):
        return f"NACK {seq} {msg.cmd_type} {msg.cmd_seq} {int(msg.code)} {msg.detail}"
    if isinstance(msg, Log):
        return f"LOG {seq} {msg.level} {msg.text.encode().hex() or '-'}"
    if isinstance(msg, SimTruth):
        vals = " ".join(str(_f64(v)) for v in (msg.q1, msg.q1_dot, msg.q2, msg.q2_dot, msg.lam))
        return f"SIM_TRUTH {seq} {msg.t_us} {vals}"
    raise AssertionError(f"not a board-to-host message: {msg!r}")


def expected_command(msg: Message, seq: int) -> str:
    """What the harness prints when psn_rx_push accepts the command ``msg``."""
    a = b = c = d = 0
    if isinstance(msg, Start):
        a, b, c, d = msg.rate_hz, msg.channel_mask, int(msg.auto_gain), msg.fixed_gain_idx
    elif isinstance(msg, SetGain):
        a, b = msg.channel, 0xFF if msg.gain_idx is None else msg.gain_idx
    elif isinstance(msg, Ping):
        a = msg.token
    return f"COMMAND {int(msg.TYPE)} {seq} {a} {b} {c} {d}"


def test_c_encodes_every_board_vector_exactly(harness: Path) -> None:
    vecs = [v for v in load_vectors() if v["kind"] == "message" and MsgType[v["type"]] < 0x80]
    assert len(vecs) >= 10
    out = run(harness, [request(message_from(v["type"], v["fields"]), v["seq"]) for v in vecs])
    for v, got in zip(vecs, out, strict=True):
        assert got == v["wire_hex"], v["name"]


def test_c_decodes_every_command_vector(harness: Path) -> None:
    vecs = [v for v in load_vectors() if v["kind"] == "message" and MsgType[v["type"]] >= 0x80]
    assert {MsgType[v["type"]] for v in vecs} == {MsgType.GET_INFO, MsgType.START, MsgType.STOP,
                                                   MsgType.SET_GAIN, MsgType.PING}
    out = run(harness, [f"DECODE {v['wire_hex']}" for v in vecs])
    assert len(out) == 2 * len(vecs)
    for i, v in enumerate(vecs):
        assert out[2 * i] == expected_command(message_from(v["type"], v["fields"]), v["seq"]), v["name"]
        assert out[2 * i + 1] == "END"


def test_c_refuses_bad_vectors_as_specified(harness: Path) -> None:
    vecs = [v for v in load_vectors() if v["kind"] == "bad"]
    out = run(harness, [f"DECODE {v['wire_hex']}" for v in vecs])
    for i, v in enumerate(vecs):
        assert out[2 * i] == v["c"], v["name"]


def test_c_receiver_drops_frames_longer_than_its_buffer(harness: Path) -> None:
    """A board-to-host INFO echoed back (38 B COBS) exceeds PSN_RX_CAP: dropped, then resync."""
    info = message_from("INFO", next(v for v in load_vectors() if v["name"] == "info_psn4")["fields"])
    out = run(harness, ["DECODE " + (encode_frame(info, 1) + encode_frame(Ping(5), 2)).hex()])
    assert out == ["DROP", expected_command(Ping(5), 2), "END"]


def test_c_receiver_declares_a_version_mismatch_only_after_a_run(harness: Path) -> None:
    """A lone CRC-valid frame of another version is noise (DROP); PSN_VERSION_RUN well-formed
    ones of one version in a row get NACK VERSION_MISMATCH, as the Python decoder's
    VERSION_RUN; an intact frame of this version in between starts the count again."""
    from firmware_protocol import VERSION_RUN
    from firmware_protocol.testvectors import craft_frame

    def alien(seq: int, version: int = 2) -> bytes:
        return craft_frame(version, int(MsgType.PING), seq, b"\x01\x00\x00\x00")

    reject = [f"REJECT 133 {s} 5 1" for s in range(VERSION_RUN - 1, 5)]
    run_only = b"".join(alien(s) for s in range(5))
    out = run(harness, ["DECODE " + run_only.hex()])
    assert out == ["DROP"] * (VERSION_RUN - 1) + reject + ["END"]
    broken = alien(0) + alien(1) + encode_frame(Ping(7), 2) + alien(3) + alien(4, version=3) + alien(5)
    out = run(harness, ["DECODE " + broken.hex()])
    assert out == ["DROP", "DROP", expected_command(Ping(7), 2), "DROP", "DROP", "DROP", "END"]
    # The line-noise frame of the issue (version 210, type 0x8E) is never a mismatch.
    noise = bytes.fromhex("03d28e") + encode_frame(Ping(0xDEADBEEF), 41)
    assert run(harness, ["DECODE " + (noise * 4).hex()]) == ["DROP"] * 4 + ["END"]


def _random_board_msg(rng: random.Random) -> Message:
    kind = rng.randrange(7)
    if kind == 0:
        n = rng.randint(1, 64)
        ch = tuple(sorted(rng.sample(range(64), n)))
        return Samples(rng.getrandbits(32), ch, tuple(rng.getrandbits(16) for _ in ch),
                       tuple(rng.getrandbits(16) for _ in ch), tuple(rng.randrange(16) for _ in ch),
                       tuple(rng.randrange(4) for _ in ch))
    if kind == 1:
        gains = tuple(struct.unpack("<f", struct.pack("<f", rng.uniform(0.1, 1e4)))[0]
                      for _ in range(rng.randint(1, 16)))
        fs = struct.unpack("<f", struct.pack("<f", rng.uniform(100, 5000)))[0]
        return Info(1, (rng.randrange(256), rng.randrange(256), rng.randrange(256)), rng.getrandbits(32),
                    rng.randint(1, 64), rng.randint(1, 16), rng.getrandbits(16), fs, gains,
                    rng.random() < 0.5)
    if kind == 2:
        return Status(rng.getrandbits(64), rng.getrandbits(32), rng.getrandbits(32), rng.getrandbits(32),
                      BoardState(rng.randrange(2)), rng.getrandbits(16), rng.getrandbits(64))
    if kind == 3:
        return Ack(rng.getrandbits(8), rng.getrandbits(32), rng.getrandbits(32))
    if kind == 4:
        code = ErrorCode(rng.randint(1, 5))
        return Nack(rng.getrandbits(8), rng.getrandbits(32), code, rng.getrandbits(32))
    if kind == 5:
        text = "".join(rng.choice("abc µ°é\u20ac\U0001f600") for _ in range(rng.randint(0, 55)))
        return Log(rng.choice((10, 20, 30, 40)), text)
    return SimTruth(rng.getrandbits(32), *(rng.uniform(-1e3, 1e3) for _ in range(5)))


def test_c_matches_python_on_random_board_messages(harness: Path) -> None:
    rng = random.Random(20261214)
    cases = [(_random_board_msg(rng), rng.getrandbits(32)) for _ in range(600)]
    out = run(harness, [request(m, s) for m, s in cases])
    for (m, s), got in zip(cases, out, strict=True):
        assert got == encode_frame(m, s).hex(), m


def test_c_rejects_out_of_range_fields(harness: Path) -> None:
    out = run(harness, [
        "SAMPLES 1 0 2 3 3 0 0 0 0 0 0 0 0",  # channels not strictly ascending
        "SAMPLES 1 0 1 64 0 0 0 0",  # channel 64
        "SAMPLES 1 0 1 0 0 0 16 0",  # gain index 16
        "SAMPLES 1 0 0",  # no channels
        "INFO 1 0 0 0 0 4 12 1000 0 0 0",  # no gains
        "NACK 1 130 4 0 0",  # NACK with OK
        "LOG 1 20 " + "41" * 241,  # text too long
    ])
    assert out == ["ERROR"] * 7


def test_c_receiver_resyncs_and_keeps_every_intact_command(harness: Path) -> None:
    rng = random.Random(7)
    cmds: list[Message] = [GetInfo(), Stop(), Ping(0), Start(1000, 0xF), SetGain(ALL_CHANNELS, None),
                           SetGain(3, 2), Start(10, 1 << 63, False, 15)]
    stream = bytearray()
    expect: list[str] = []
    for i in range(300):
        if rng.random() < 0.3:
            stream += bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 80))) + b"\x00"
        msg = rng.choice(cmds)
        stream += encode_frame(msg, i)
        expect.append(expected_command(msg, i))
    out = run(harness, ["DECODE " + stream.hex()])
    assert out[-1] == "END"
    commands = [line for line in out if line.startswith("COMMAND")]
    # A garbage burst can fake a frame only with a 2**-16 CRC collision; none in this seed.
    assert commands == expect
    assert all(line in ("DROP", "END") or line.startswith(("COMMAND", "REJECT")) for line in out)


def test_c_decodes_random_commands_like_python(harness: Path) -> None:
    rng = random.Random(11)
    cases: list[tuple[Message, int]] = []
    for _ in range(400):
        kind = rng.randrange(5)
        if kind == 0:
            msg: Message = Start(rng.randint(1, 65535), rng.randint(1, 2**64 - 1), rng.random() < 0.5,
                                 rng.randrange(16))
        elif kind == 1:
            gain = rng.choice((None, rng.randrange(16)))
            msg = SetGain(rng.choice((ALL_CHANNELS, rng.randrange(64))), gain)
        elif kind == 2:
            msg = Ping(rng.getrandbits(32))
        else:
            msg = rng.choice((GetInfo(), Stop()))
        cases.append((msg, rng.getrandbits(32)))
    stream = b"".join(encode_frame(m, s) for m, s in cases)
    out = run(harness, ["DECODE " + stream.hex()])
    assert out == [expected_command(m, s) for m, s in cases] + ["END"]


def _sanitizer_harness(tmp_path: Path) -> Path | None:
    exe = tmp_path / "psn_harness_asan"
    res = subprocess.run([GCC, *STRICT, "-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                          "-I", str(C_DIR), "-o", str(exe), str(C_DIR / "psn_proto.c"),
                          str(C_DIR / "test_harness.c")], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        return None
    probe = subprocess.run([str(exe)], input="", capture_output=True, text=True, check=False)
    return exe if probe.returncode == 0 else None


def test_c_under_address_and_ub_sanitizers(tmp_path: Path) -> None:
    """Random bytes and every vector through the receiver and encoders with ASan + UBSan."""
    exe = _sanitizer_harness(tmp_path)
    if exe is None:
        pytest.skip("gcc here cannot build or run -fsanitize=address,undefined binaries")
    rng = random.Random(3)
    noise = bytes(rng.getrandbits(8) for _ in range(30000))
    lines = ["DECODE " + noise.hex()]
    lines += [f"DECODE {v['wire_hex']}" for v in load_vectors()]
    lines += [request(_random_board_msg(rng), rng.getrandbits(32)) for _ in range(200)]
    res = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True,
                         check=False, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "runtime error" not in res.stderr, res.stderr[-2000:]


def test_c_check_start_limits(harness: Path) -> None:
    def req(msg: Start) -> str:
        return f"CHECK_START {encode_frame(msg, 1).hex()} 4 4 1000"

    out = run(harness, [req(Start(1000, 0xF)), req(Start(1001, 0xF)), req(Start(1000, 0x10)),
                        req(Start(1000, 0x1, False, 3)), req(Start(1000, 0x1, False, 4))])
    assert out == ["0", "3", "3", "0", "3"]


def test_c_compiles_with_strict_warnings(tmp_path: Path) -> None:
    """Firmware projects often build with -Wconversion and -pedantic; the codec must stay clean."""
    res = subprocess.run([GCC, *STRICT, "-pedantic", "-Wconversion", "-Wsign-conversion", "-Wshadow",
                          "-Wstrict-prototypes", "-Os", "-c", str(C_DIR / "psn_proto.c"),
                          "-o", str(tmp_path / "psn_proto.o")], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
