"""The observer encodings: every payload round-trips, headers are checked, and the documented
offsets hold (docs/observers.md is what a C reader goes by)."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psn_daemon.client import DATAGRAM, StreamFormatError
from psn_daemon.client import decode as decode_datagram
from psn_daemon.messages import Estimate, EstimateFlag, Health, TrackState
from psn_daemon.publish import encoding as enc
from psn_daemon.sinks.base import StepDetail
from psn_daemon.sinks.udp_stream import encode as encode_datagram

u64 = st.integers(0, 2**64 - 1)
anyf = st.floats(allow_nan=True, allow_infinity=True)


def same_float(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


@st.composite
def details(draw: st.DrawFn) -> enc.Detail:
    m = draw(st.integers(1, 24))
    ints = st.lists(st.integers(-2**31, 2**31 - 1), min_size=m, max_size=m)
    u8s = st.lists(st.integers(0, 255), min_size=m, max_size=m)
    fl = st.lists(anyf, min_size=m, max_size=m)
    return enc.Detail(index=draw(u64), t_board_us=draw(u64), t_host_ns=draw(u64),
                      loop_us=draw(anyf), counts=tuple(draw(ints)), gain_idx=tuple(draw(u8s)),
                      signal=tuple(draw(fl)), h_pred=tuple(draw(fl)),
                      innovation=tuple(draw(fl)), status=tuple(draw(u8s)))


@settings(max_examples=80, deadline=None)
@given(details())
def test_detail_round_trip(d: enc.Detail) -> None:
    data = enc.encode_detail(d)
    assert len(data) == enc.detail_size(d.m) and len(data) % 8 == 0
    back = enc.decode_detail(data)
    assert (back.index, back.t_board_us, back.t_host_ns, back.counts, back.gain_idx,
            back.status) == (d.index, d.t_board_us, d.t_host_ns, d.counts, d.gain_idx, d.status)
    assert same_float(back.loop_us, d.loop_us)
    for f in ("signal", "h_pred", "innovation"):
        assert all(same_float(a, b) for a, b in zip(getattr(back, f), getattr(d, f), strict=True))


def test_detail_offsets_as_documented() -> None:
    """A C reader finds each array at 48 + k*8m (floats), 48 + 24m (counts), 48 + 28m and
    48 + 29m (gain, status), with m at byte 40."""
    m = 3
    d = StepDetail(counts=(10, 20, 30), gain_idx=(0, 1, 2), signal=(1.5, 2.5, 3.5),
                   h_pred=(4.0, 5.0, 6.0), innovation=(-1.0, 0.0, math.nan), status=(0, 3, 1),
                   loop_us=12.5)
    buf = bytes(enc.DetailPacker(m).pack(7, 1000, 2000, d))
    assert buf[:4] == b"PSND" and struct.unpack_from("<HH", buf, 4) == (1, len(buf))
    assert struct.unpack_from("<QQQdH", buf, 8) == (7, 1000, 2000, 12.5, 3)
    assert struct.unpack_from("<3d", buf, 48) == (1.5, 2.5, 3.5)
    assert struct.unpack_from("<3d", buf, 48 + 8 * m) == (4.0, 5.0, 6.0)
    assert struct.unpack_from("<3i", buf, 48 + 24 * m) == (10, 20, 30)
    assert tuple(buf[48 + 28 * m:48 + 29 * m]) == (0, 1, 2)
    assert tuple(buf[48 + 29 * m:48 + 30 * m]) == (0, 3, 1)
    assert buf[48 + 30 * m:] == b"\0" * (len(buf) - 48 - 30 * m)


def test_detail_packer_reuses_its_buffer_and_checks_lengths() -> None:
    p = enc.DetailPacker(2)
    d = StepDetail((1, 2), (0, 0), (1.0, 2.0), (1.0, 2.0), (0.0, 0.0), (0, 0), 1.0)
    assert p.pack(0, 0, 0, d) is p.buf
    with pytest.raises(ValueError, match="2 values"):
        p.pack(0, 0, 0, StepDetail((1,), (0,), (1.0,), (1.0,), (0.0,), (0,), 1.0))
    with pytest.raises(struct.error):
        p.pack(0, 0, 0, StepDetail((1, 2), (0, 256), (1.0, 2.0), (1.0, 2.0), (0.0, 0.0),
                                   (0, 0), 1.0))
    with pytest.raises(ValueError, match="sensors"):
        enc.DetailPacker(0)


@settings(max_examples=80, deadline=None)
@given(st.builds(enc.Event, number=u64, t_board_us=st.none() | st.integers(0, 2**63 - 1),
                 t_host_ns=u64, level=st.sampled_from(enc.LEVELS), text=st.text(max_size=300)))
def test_event_round_trip(ev: enc.Event) -> None:
    back = enc.decode_event(enc.encode_event(ev))
    assert back == ev


def test_event_long_text_is_cut_visibly_and_bad_level_refused() -> None:
    ev = enc.Event(1, None, 2, "WARN", "é" * 40000)   # 80 000 bytes of UTF-8
    data = enc.encode_event(ev)
    assert len(data) <= 0xFFFF
    back = enc.decode_event(data)
    assert back.text.endswith("...") and back.text[:-3] == "é" * len(back.text[:-3])
    with pytest.raises(ValueError, match="level"):
        enc.encode_event(enc.Event(0, None, 0, "DEBUG", "x"))


@settings(max_examples=60, deadline=None)
@given(u64, st.lists(anyf, min_size=5, max_size=5))
def test_truth_round_trip(t: int, x: list[float]) -> None:
    back = enc.decode_truth(enc.encode_truth(t, np.array(x)))
    assert back.t_board_us == t and all(same_float(a, b) for a, b in zip(back.x, x, strict=True))


@st.composite
def estimates(draw: st.DrawFn) -> Estimate:
    fl = st.floats(allow_nan=True, allow_infinity=False)
    return Estimate(seq=draw(st.integers(0, 2**32 - 1)), t_board_us=draw(u64),
                    t_host_ns=draw(u64), x=np.array(draw(st.lists(fl, min_size=5, max_size=5))),
                    P=np.array(draw(st.lists(fl, min_size=25, max_size=25))).reshape(5, 5),
                    nis=draw(fl), n_used=draw(st.integers(0, 255)),
                    health=draw(st.sampled_from(Health)),
                    flags=EstimateFlag(draw(st.integers(0, 63))), index=draw(u64),
                    track=draw(st.sampled_from(TrackState)), track_age_s=draw(fl))


@settings(max_examples=60, deadline=None)
@given(estimates(), u64)
def test_estimate_is_the_controller_datagram(est: Estimate, t_send: int) -> None:
    """The estimate topic carries the controller stream's bytes, so a new datagram version
    reaches observers with no change here."""
    data = enc.encode_estimate(est, t_send)
    assert data == encode_datagram(est, t_send) and len(data) == DATAGRAM.size
    back = enc.decode_estimate(data)
    ref = decode_datagram(data)
    assert (back.seq, back.index, back.track, back.t_send_ns) == \
        (ref.seq, est.index, est.track, t_send)
    assert np.array_equal(back.x, est.x, equal_nan=True)
    assert np.array_equal(back.P, est.P, equal_nan=True)


def test_health_round_trip_is_strict_json() -> None:
    h = enc.HealthReport(t_host_ns=123, health=Health.WARN, reasons=("NIS average 9",),
                         status={"x": [1.0, math.nan], "track": TrackState.LOST,
                                 "n": np.int64(4), "arr": np.array([1.5, math.inf])})
    data = enc.encode_health(h)
    doc = json.loads(data)   # strict: no NaN tokens
    assert b"NaN" not in data and b"Infinity" not in data
    assert doc["format"] == "psn.health" and doc["version"] == 1
    back = enc.decode_health(data)
    assert back == h
    assert back.status == {"x": [1.0, None], "track": "LOST", "n": 4, "arr": [1.5, None]}


def test_info_round_trip_from_config() -> None:
    from pathlib import Path

    from psn_daemon.config import load_config

    cfg = load_config(Path(__file__).parents[1] / "config" / "psn4.yaml")
    info = enc.info_from_config(cfg, "left-gripper")
    back = enc.decode_info(enc.encode_info(info))
    assert back == info and back.config_yaml == cfg.text and cfg.text
    assert back.sensor_names == cfg.sensor_names
    assert back.sensors[1].alpha_rad == cfg.sensors[1].alpha
    assert back.formats["estimate"] == DATAGRAM.unpack_from(enc.encode_estimate(
        Estimate(0, 0, 0, np.zeros(5), np.eye(5), 0.0, 0, Health.OK, EstimateFlag.NONE)))[1]
    assert back.object["radius"] == cfg.object.radius


def test_keys_and_selectors() -> None:
    k = enc.keys("left")
    assert (k.estimate, k.detail, k.info) == ("psn/left/estimate", "psn/left/detail",
                                             "psn/left/info")
    assert enc.parse_key("psn/left/sim_truth") == ("left", "sim_truth")
    assert enc.selector("estimate") == "psn/*/estimate"
    assert enc.selector(device="left") == "psn/left/**"
    for bad in ("", "a/b", "a*", "x$y", "a" * 65, "a b"):
        with pytest.raises(ValueError, match="device name"):
            enc.keys(bad)
    for bad in ("psn/left", "other/left/estimate", "psn/left/nope", "psn/a/b/estimate"):
        with pytest.raises(enc.PublishFormatError):
            enc.parse_key(bad)


@pytest.mark.parametrize("decode, good", [
    (enc.decode_detail, enc.encode_detail(enc.Detail(0, 0, 0, 0.0, (1,), (0,), (1.0,), (1.0,),
                                                     (0.0,), (0,)))),
    (enc.decode_event, enc.encode_event(enc.Event(0, 5, 0, "INFO", "hi"))),
    (enc.decode_truth, enc.encode_truth(0, (0.0,) * 5)),
])
def test_binary_headers_are_checked(decode, good: bytes) -> None:
    decode(good)
    for bad, what in ((good[:6], "shorter"), (b"XXXX" + good[4:], "magic"),
                      (good[:4] + b"\x09\x00" + good[6:], "version"),
                      (good + b"\0", "header says")):
        with pytest.raises(enc.PublishFormatError, match=what):
            decode(bad)
    with pytest.raises(StreamFormatError):   # one except covers every topic
        decode(b"")


def test_json_headers_are_checked() -> None:
    good = enc.encode_health(enc.HealthReport(1, Health.OK))
    enc.decode_health(good)
    for bad in (b"{", b"[]", b'{"format":"psn.info","version":1}',
                good.replace(b'"version":1', b'"version":2'),
                good.replace(b'"health":"OK"', b'"health":"FINE"')):
        with pytest.raises(enc.PublishFormatError):
            enc.decode_health(bad)
    with pytest.raises(enc.PublishFormatError):
        enc.decode_info(b'{"format":"psn.info","version":1,"device":"a"}')
