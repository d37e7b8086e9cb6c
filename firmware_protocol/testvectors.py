"""Shared test vectors: message fields and their exact wire bytes (``vectors/vectors.json``).

Both the Python codec and the C codec (``c/psn_proto.c``) are tested against the same file.
The file is *frozen*: a change to the codec that alters a byte fails the tests instead of
silently rewriting the vectors. Regenerate deliberately (and bump PROTOCOL_VERSION if the
layout changed) with::

    .venv/bin/python -m firmware_protocol.testvectors --write

Vector kinds (``"kind"``):

* ``"message"``: ``type`` (MsgType name), ``seq``, ``fields`` (JSON form of the dataclass) and
  ``wire_hex`` (COBS + delimiter). Both codecs must produce and accept exactly these bytes.
* ``"bad"``: ``wire_hex`` of a frame a receiver must refuse, ``python`` (the FrameError class
  name :func:`decode_frame` returns) and ``c`` (what ``psn_rx_push`` reports for a command
  receiver: ``DROP`` or ``REJECT <type> <seq> <error> <detail>``).
"""

from __future__ import annotations

import argparse
import binascii
import json
from dataclasses import fields as dc_fields
from importlib import resources
from pathlib import Path
from typing import Any

from cobs import cobs

from .commands import MESSAGE_CLASSES, GetInfo, Message, Ping, SetGain, Start, Stop
from .framing import HEADER, encode_frame, encode_raw
from .messages import (
    Ack,
    BoardState,
    ErrorCode,
    Info,
    Log,
    LogLevel,
    MsgType,
    Nack,
    Samples,
    SimTruth,
    Status,
)

VECTORS_FILE = "vectors.json"


def vectors_path() -> Path:
    """Path of the bundled ``vectors/vectors.json``."""
    return Path(str(resources.files("firmware_protocol") / "vectors" / VECTORS_FILE))


def fields_of(msg: Message) -> dict[str, Any]:
    """JSON-ready field dict of a message (tuples become lists, enums ints)."""
    out: dict[str, Any] = {}
    for f in dc_fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, tuple):
            v = list(v)
        elif isinstance(v, int) and not isinstance(v, bool):
            v = int(v)
        out[f.name] = v
    return out


def message_from(type_name: str, fields: dict[str, Any]) -> Message:
    """Inverse of :func:`fields_of`: build the dataclass named by its MsgType name."""
    cls = MESSAGE_CLASSES[int(MsgType[type_name])]
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    if cls is Status:
        kw["state"] = BoardState(kw["state"])
    if cls is Nack:
        kw["code"] = ErrorCode(kw["code"])
    return cls(**kw)


def load_vectors() -> list[dict[str, Any]]:
    """The bundled vectors as a list of dicts."""
    return json.loads(vectors_path().read_text(encoding="utf-8"))["vectors"]


def _messages() -> list[tuple[str, Message, int]]:
    return [
        ("info_psn4", Info(1, (1, 2, 3), 0x00C0FFEE, 4, 12, 1000, 3300.0, (1.0, 4.0, 16.0, 64.0)), 0),
        ("info_sim_one_gain", Info(1, (0, 1, 0), 7, 64, 16, 500, 2500.0, (2.5,), simulated=True), 1),
        ("samples_4ch", Samples(123456, (0, 1, 2, 3), (0, 100, 200, 300), (1000, 2000, 3000, 65535),
                                (0, 1, 2, 15), (0, 1, 2, 3)), 7),
        ("samples_1ch_zero_bytes", Samples(0, (0,), (0,), (0,), (0,), (0,)), 0),
        ("samples_seq_wrap", Samples(0xFFFFFFFF, (5, 9), (12, 512), (4095, 17), (3, 0), (1, 0)), 0xFFFFFFFF),
        ("samples_64ch", Samples(4_000_000_000, tuple(range(64)), tuple(15 * i for i in range(64)),
                                 tuple((977 * i) % 65536 for i in range(64)),
                                 tuple(i % 16 for i in range(64)), tuple(i % 4 for i in range(64))), 254),
        # The raw frame's only zero is at offset 4, then 254 non-zero bytes end it: the COBS
        # encoding ends with a full 0xFF block and no trailing code byte.
        ("samples_cobs_block_ends_frame", Samples(
            0x01010101, tuple(range(1, 42)), tuple(0x0101 + i for i in range(41)),
            tuple(0x0201 + i for i in range(41)), tuple(1 + i % 15 for i in range(41)),
            tuple(i % 4 for i in range(41))), 0x01000101),
        ("status_streaming", Status(3_600_000_123, 2, 5, 1, BoardState.STREAMING, 1000, 0xF), 100),
        ("status_idle", Status(0, 0, 0, 0, BoardState.IDLE, 0, 0), 1),
        ("ack_ping", Ack(int(MsgType.PING), 41, 0xDEADBEEF), 42),
        ("ack_start", Ack(int(MsgType.START), 3, 0), 11),
        ("nack_bad_state", Nack(int(MsgType.START), 4, ErrorCode.BAD_STATE, 0), 12),
        ("nack_version", Nack(int(MsgType.GET_INFO), 0, ErrorCode.VERSION_MISMATCH, 1), 13),
        ("log_info", Log(int(LogLevel.INFO), "gain table loaded, 4 stages"), 14),
        ("log_utf8", Log(int(LogLevel.WARNING), "Umgebungslicht zu hoch: 12 µW"), 15),
        ("log_empty", Log(int(LogLevel.DEBUG), ""), 16),
        ("sim_truth", SimTruth(1000, 12.5, -250.0, 80.25, 0.0, 0.8), 17),
        ("get_info", GetInfo(), 0),
        ("start_auto", Start(1000, 0xF, True, 0), 1),
        ("start_fixed_64ch", Start(500, 0xFFFFFFFFFFFFFFFF, False, 3), 2),
        ("stop", Stop(), 3),
        ("set_gain_fixed", SetGain(2, 5), 4),
        ("set_gain_all_auto", SetGain(0xFF, None), 5),
        ("ping", Ping(0xDEADBEEF), 41),
        ("ping_seq_wrap", Ping(0), 0xFFFFFFFF),
    ]


def craft_frame(version: int, msg_type: int, seq: int, payload: bytes) -> bytes:
    """Wire bytes of an arbitrary (possibly illegal) frame with a correct CRC, for tests and faults."""
    raw = HEADER.pack(version, msg_type, seq) + payload
    raw += binascii.crc_hqx(raw, 0xFFFF).to_bytes(2, "big")
    return cobs.encode(raw) + b"\x00"


def _bad() -> list[dict[str, Any]]:
    good = encode_raw(Ping(7), 9)
    flipped = bytearray(good)
    flipped[7] ^= 0x04
    return [
        {"name": "bad_crc_ping", "wire_hex": (cobs.encode(bytes(flipped)) + b"\x00").hex(),
         "python": "CrcError", "c": "DROP"},
        {"name": "bad_cobs", "wire_hex": "05112200", "python": "CobsError", "c": "DROP"},
        {"name": "bad_too_short", "wire_hex": "03018200", "python": "TruncatedError", "c": "DROP"},
        {"name": "bad_version_ping", "wire_hex": craft_frame(2, 0x85, 9, b"\x01\x00\x00\x00").hex(),
         "python": "ProtocolVersionError", "c": "DROP"},
        {"name": "bad_unknown_type", "wire_hex": craft_frame(1, 0x99, 10, b"").hex(),
         "python": "UnknownTypeError", "c": "REJECT 153 10 1 0"},
        {"name": "bad_length_ping", "wire_hex": craft_frame(1, 0x85, 11, b"\x01\x02\x03").hex(),
         "python": "MalformedError", "c": "REJECT 133 11 2 3"},
        {"name": "bad_start_gain_mode", "wire_hex": craft_frame(
            1, 0x82, 12, (1000).to_bytes(2, "little") + (15).to_bytes(8, "little") + b"\x07\x00").hex(),
         "python": "MalformedError", "c": "REJECT 130 12 3 10"},
    ]


def build_vectors() -> dict[str, Any]:
    """Vectors from the current codec (used by ``--write`` and by the freeze test)."""
    vecs: list[dict[str, Any]] = []
    for name, msg, seq in _messages():
        vecs.append({"kind": "message", "name": name, "type": msg.TYPE.name, "seq": seq,
                     "fields": fields_of(msg), "wire_hex": encode_frame(msg, seq).hex()})
    for bad in _bad():
        vecs.append({"kind": "bad", **bad})
    return {"spec": "psn-protocol-vectors/1", "protocol_version": 1, "vectors": vecs}


def dumps(doc: dict[str, Any]) -> str:
    """JSON text with one vector per line (readable diffs)."""
    head = {k: v for k, v in doc.items() if k != "vectors"}
    lines = [json.dumps(v, ensure_ascii=False) for v in doc["vectors"]]
    return (json.dumps(head, ensure_ascii=False)[:-1] + ', "vectors": [\n'
            + ",\n".join(lines) + "\n]}\n")


def main(argv: list[str] | None = None) -> int:
    """``--write`` regenerates vectors.json; without it, print the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="overwrite the bundled vectors.json")
    args = ap.parse_args(argv)
    text = dumps(build_vectors())
    if args.write:
        vectors_path().write_text(text, encoding="utf-8")
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
