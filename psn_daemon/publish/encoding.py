"""What the daemon publishes for observers, byte for byte: key expressions and payload encodings.

Pure: no Zenoh, no I/O. The Zenoh sink (:mod:`psn_daemon.sinks.zenoh_sink`) encodes with this
module and the subscribers (``psn-daemon view``, tests, third-party tools) decode with it. The
layouts are written down for C and C++ readers in docs/observers.md.

Every key lives under ``psn/<device>/``:

============ ============================================= =====================================
key          payload                                       when
============ ============================================= =====================================
estimate     the controller datagram (:mod:`psn_daemon.client`, every estimate
             magic ``PSNE``, same version and bytes)
detail       :class:`Detail`, magic ``PSND``                at ``detail_rate_hz`` and on every
                                                           notable step
event        :class:`Event`, magic ``PSNV``                 every event
sim_truth    :class:`Truth`, magic ``PSNT``                 every SIM_TRUTH frame
health       :class:`HealthReport`, UTF-8 JSON              once a second and on every change
info         :class:`DeviceInfo`, UTF-8 JSON                answered by a queryable
============ ============================================= =====================================

The binary payloads share the datagram's 8-byte header: ``char[4]`` magic, ``u16`` version,
``u16`` total length in bytes; all little-endian, every field at a multiple of its size. A
reader checks the magic, reads the versions it knows and refuses others
(:class:`PublishFormatError`). The JSON payloads are strict JSON (no NaN: non-finite numbers are
``null``) with ``"format"`` and ``"version"`` members.

Units: mm, s, rad inside the state; signals in mV; board times in µs (``t_board_us``), host
times in ns of ``CLOCK_MONOTONIC`` (``t_host_ns``).
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from psn_daemon.client import VERSION as ESTIMATE_VERSION
from psn_daemon.client import StreamEstimate, StreamFormatError
from psn_daemon.client import decode as _decode_datagram
from psn_daemon.messages import Estimate, Health
from psn_daemon.sinks.udp_stream import DatagramPacker

#: Prefix of every key expression.
ROOT = "psn"
#: The parts under ``psn/<device>/``.
TOPICS = ("estimate", "detail", "event", "health", "sim_truth", "info")
#: Device names: letters, digits, ``_ . -`` (no ``/`` nor Zenoh's wildcards ``* $ ? #``).
_DEVICE_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")

#: Zenoh encodings the sink declares (MIME type; the schema after ``;``).
ENCODING_BINARY = "application/octet-stream"
ENCODING_JSON = "application/json"

DETAIL_MAGIC = b"PSND"
DETAIL_VERSION = 1
EVENT_MAGIC = b"PSNV"
EVENT_VERSION = 1
TRUTH_MAGIC = b"PSNT"
TRUTH_VERSION = 1
HEALTH_FORMAT = "psn.health"
HEALTH_VERSION = 1
INFO_FORMAT = "psn.info"
INFO_VERSION = 1

#: Format versions this module writes, by topic (published in :class:`DeviceInfo`).
FORMAT_VERSIONS: dict[str, int] = {
    "estimate": ESTIMATE_VERSION, "detail": DETAIL_VERSION, "event": EVENT_VERSION,
    "sim_truth": TRUTH_VERSION, "health": HEALTH_VERSION, "info": INFO_VERSION}

_HEAD = struct.Struct("<4sHH")
#: detail header: magic, version, length, index, t_board_us, t_host_ns, loop_us, m, 6 reserved
DETAIL_HEADER = struct.Struct("<4sHHQQQdH6x")
#: event header: magic, version, length, number, t_board_us (-1: unknown), t_host_ns, level,
#: 3 reserved, text length; the UTF-8 text follows
EVENT_HEADER = struct.Struct("<4sHHQqQB3xI")
#: sim_truth: magic, version, length, t_board_us, x_true[5]
TRUTH = struct.Struct("<4sHHQ5d")
assert DETAIL_HEADER.size == 48 and EVENT_HEADER.size == 40 and TRUTH.size == 56

#: event levels on the wire (u8)
LEVELS = ("INFO", "WARN", "ERROR")
_LEVEL_CODE = {name: i for i, name in enumerate(LEVELS)}
#: the longest event text in bytes (the total length is a u16)
MAX_EVENT_TEXT = 0xFFFF - EVENT_HEADER.size
_U64 = 0xFFFFFFFFFFFFFFFF


class PublishFormatError(StreamFormatError):
    """A payload is not a psn observer message of a version this reader knows (wrong magic,
    version, length or content). A :class:`~psn_daemon.client.StreamFormatError`, as the
    estimate's own errors are, so one ``except`` covers every topic."""


# -- key expressions ---------------------------------------------------------------------------


def check_device(name: str) -> str:
    """``name`` if it is a valid device name, else :class:`ValueError` saying what is allowed."""
    if not isinstance(name, str) or not _DEVICE_RE.fullmatch(name):
        raise ValueError(f"device name {name!r}: use 1 to 64 letters, digits, '_', '.' or '-' "
                         "(it becomes a part of the Zenoh key psn/<device>/...)")
    return name


@dataclass(frozen=True)
class Keys:
    """The key expressions of one device (``psn/<device>/<topic>``)."""

    device: str
    estimate: str
    detail: str
    event: str
    health: str
    sim_truth: str
    info: str


def keys(device: str) -> Keys:
    """The keys of ``device``; :class:`ValueError` for an invalid name (:func:`check_device`)."""
    check_device(device)
    base = f"{ROOT}/{device}/"
    return Keys(device, *(base + t for t in TOPICS))


def selector(topic: str = "**", device: str = "*") -> str:
    """A key expression to subscribe to: one topic of every device (``psn/*/estimate``), every
    topic of one device (``selector(device="left")``: ``psn/left/**``), or everything."""
    if topic != "**" and topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r}; topics: {', '.join(TOPICS)}")
    if device != "*":
        check_device(device)
    return f"{ROOT}/{device}/{topic}"


def parse_key(key: str) -> tuple[str, str]:
    """``(device, topic)`` of a received sample's key; :class:`PublishFormatError` if it is not
    one of ours."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != ROOT or parts[2] not in TOPICS \
            or not _DEVICE_RE.fullmatch(parts[1]):
        raise PublishFormatError(f"key {key!r} is not psn/<device>/<topic>")
    return parts[1], parts[2]


def _check_head(data: bytes | bytearray | memoryview, magic: bytes, versions: tuple[int, ...],
                what: str, min_size: int) -> int:
    """The version of a binary payload after checking its magic, version and length."""
    if len(data) < min_size:
        raise PublishFormatError(f"{what} of {len(data)} bytes is shorter than its {min_size}-byte "
                                 "header")
    m, version, length = _HEAD.unpack_from(data, 0)
    if m != magic:
        raise PublishFormatError(f"{what}: bad magic {bytes(m)!r}, expected {magic!r}")
    if version not in versions:
        raise PublishFormatError(f"{what} version {version}, this reader knows "
                                 f"{', '.join(map(str, versions))}: update psn_daemon on one side")
    if length != len(data):
        raise PublishFormatError(f"{what} of {len(data)} bytes, its header says {length}")
    return int(version)


# -- estimate ----------------------------------------------------------------------------------

#: Packs an estimate into the controller datagram's reusable buffer (one per publisher): the
#: estimate topic carries exactly the controller stream's bytes and versions.
EstimatePacker = DatagramPacker


def encode_estimate(est: Estimate, t_send_ns: int = 0) -> bytes:
    """An estimate as its payload (a fresh ``bytes``; the sink packs into a reused buffer)."""
    return bytes(DatagramPacker().pack(est, t_send_ns))


def decode_estimate(data: bytes | bytearray | memoryview, t_recv_ns: int = 0) -> StreamEstimate:
    """An estimate payload, any datagram version :mod:`psn_daemon.client` reads (its
    :class:`~psn_daemon.client.StreamFormatError` for anything else)."""
    return _decode_datagram(data, t_recv_ns)


# -- detail ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Detail:
    """Per-sensor detail of one step, in the config's sensor order (m values per field).

    :param index: the estimate's ``index`` this detail belongs to.
    :param t_board_us: board time of the step, µs.
    :param t_host_ns: host receive time of its frame, ns.
    :param loop_us: the longest loop time since the previous detail, µs (NaN: unknown).
    :param counts: raw ADC counts (0 where the channel is absent from the sweep).
    :param gain_idx: gain index per channel.
    :param signal: calibrated signal, mV (NaN where no sample).
    :param h_pred: eq. (1)'s predicted measurement h(x̂) at the prior, mV (NaN: out of model).
    :param innovation: y - h(x̂), mV (NaN where not used).
    :param status: the EKF's code per sensor (0 USED, 1 MISSING, 2 OUT_OF_MODEL, 3 GATED,
        4 REJECTED; :mod:`psn_daemon.estimation.ekf`).
    """

    index: int
    t_board_us: int
    t_host_ns: int
    loop_us: float
    counts: tuple[int, ...]
    gain_idx: tuple[int, ...]
    signal: tuple[float, ...]
    h_pred: tuple[float, ...]
    innovation: tuple[float, ...]
    status: tuple[int, ...]

    @property
    def m(self) -> int:
        return len(self.counts)


def detail_size(m: int) -> int:
    """Bytes of a detail of ``m`` sensors: the 48-byte header, 30 bytes per sensor, padded to a
    multiple of 8."""
    return (DETAIL_HEADER.size + 30 * m + 7) & ~7


#: the most sensors a detail holds (its length is a u16)
MAX_DETAIL_SENSORS = (0xFFF8 - DETAIL_HEADER.size) // 30


def _detail_struct(m: int) -> struct.Struct:
    """The whole detail of m sensors as one struct: header, then signal, h_pred, innovation
    (f64[m] each), counts (i32[m]), gain_idx and status (u8[m] each), zero padding."""
    pad = detail_size(m) - DETAIL_HEADER.size - 30 * m
    return struct.Struct(f"<4sHHQQQdH6x{m}d{m}d{m}d{m}i{m}B{m}B{pad}x")


class DetailPacker:
    """Packs a :class:`~psn_daemon.sinks.base.StepDetail` into one reusable buffer with a
    single ``struct.pack_into`` (m is fixed by the config). Not thread-safe; one per publisher.

    :param m: sensors per detail.
    """

    def __init__(self, m: int) -> None:
        if not 0 < m <= MAX_DETAIL_SENSORS:
            raise ValueError(f"a detail holds 1 to {MAX_DETAIL_SENSORS} sensors, not {m}")
        self.m = m
        self._st = _detail_struct(m)
        self.buf = bytearray(self._st.size)
        self._pack = self._st.pack_into

    def pack(self, index: int, t_board_us: int, t_host_ns: int, d: Any) -> bytearray:
        """Fill the buffer from ``d`` (a StepDetail or :class:`Detail`: sequences of m values);
        returns the buffer itself (valid until the next call).

        :raises ValueError: a field does not hold m values.
        :raises struct.error: a value does not fit its type (a gain index above 255...).
        """
        m = self.m
        if not (len(d.counts) == len(d.gain_idx) == len(d.signal) == len(d.h_pred)
                == len(d.innovation) == len(d.status) == m):
            raise ValueError(f"detail fields must hold {m} values each")
        self._pack(self.buf, 0, DETAIL_MAGIC, DETAIL_VERSION, self._st.size, index & _U64,
                   t_board_us & _U64, t_host_ns & _U64, d.loop_us, m, *d.signal, *d.h_pred,
                   *d.innovation, *d.counts, *d.gain_idx, *d.status)
        return self.buf


def encode_detail(d: Detail) -> bytes:
    """A :class:`Detail` as its payload (a fresh ``bytes``)."""
    return bytes(DetailPacker(d.m).pack(d.index, d.t_board_us, d.t_host_ns, d))


def decode_detail(data: bytes | bytearray | memoryview) -> Detail:
    """A detail payload; :class:`PublishFormatError` if it is not one of a known version."""
    _check_head(data, DETAIL_MAGIC, (DETAIL_VERSION,), "detail", DETAIL_HEADER.size)
    _, _, _, index, t_board, t_host, loop_us, m = DETAIL_HEADER.unpack_from(data, 0)
    if len(data) != detail_size(m):
        raise PublishFormatError(f"detail of {m} sensors has {len(data)} bytes, expected "
                                 f"{detail_size(m)}")
    v = _detail_struct(m).unpack_from(data, 0)[8:]
    return Detail(index=index, t_board_us=t_board, t_host_ns=t_host, loop_us=loop_us,
                  signal=v[0:m], h_pred=v[m:2 * m], innovation=v[2 * m:3 * m],
                  counts=v[3 * m:4 * m], gain_idx=v[4 * m:5 * m], status=v[5 * m:6 * m])


# -- event -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Event:
    """A state change (transition, gain switch, re-handshake, fault...).

    :param number: the event's number since the daemon started (0, 1, 2, ...; a gap is a lost
        event).
    :param t_board_us: board time, µs, or None where the event has none.
    :param t_host_ns: host time of the event, ns.
    :param level: ``INFO``, ``WARN`` or ``ERROR``.
    :param text: what happened, one line.
    """

    number: int
    t_board_us: int | None
    t_host_ns: int
    level: str
    text: str


def _clip_utf8(text: str, limit: int) -> bytes:
    """``text`` in UTF-8, cut at a character boundary to at most ``limit`` bytes; a cut text
    ends in ``...`` so that a reader sees it was cut."""
    raw = text.encode("utf-8", "replace")
    if len(raw) <= limit:
        return raw
    return raw[:limit - 3].decode("utf-8", "ignore").encode() + b"..."


def encode_event(ev: Event) -> bytes:
    """An :class:`Event` as its payload; a text beyond :data:`MAX_EVENT_TEXT` bytes is cut.

    :raises ValueError: an unknown level.
    """
    code = _LEVEL_CODE.get(ev.level)
    if code is None:
        raise ValueError(f"event level {ev.level!r}, expected one of {', '.join(LEVELS)}")
    text = _clip_utf8(ev.text, MAX_EVENT_TEXT)
    tb = -1 if ev.t_board_us is None else ev.t_board_us
    return EVENT_HEADER.pack(EVENT_MAGIC, EVENT_VERSION, EVENT_HEADER.size + len(text),
                             ev.number & _U64, tb, ev.t_host_ns & _U64, code, len(text)) + text


def decode_event(data: bytes | bytearray | memoryview) -> Event:
    """An event payload; :class:`PublishFormatError` if it is not one of a known version."""
    _check_head(data, EVENT_MAGIC, (EVENT_VERSION,), "event", EVENT_HEADER.size)
    _, _, _, number, tb, th, code, n = EVENT_HEADER.unpack_from(data, 0)
    if EVENT_HEADER.size + n != len(data):
        raise PublishFormatError(f"event text of {n} bytes in a {len(data)}-byte payload")
    if code >= len(LEVELS):
        raise PublishFormatError(f"unknown event level {code}")
    try:
        text = bytes(data[EVENT_HEADER.size:]).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PublishFormatError(f"event text is not UTF-8: {exc}") from None
    return Event(number=number, t_board_us=None if tb < 0 else tb, t_host_ns=th,
                 level=LEVELS[code], text=text)


# -- sim_truth ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Truth:
    """The simulated board's true state.

    :param t_board_us: board time, µs.
    :param x: ``[q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]`` in the gripper frame.
    """

    t_board_us: int
    x: tuple[float, float, float, float, float]


def encode_truth(t_board_us: int, x: Sequence[float]) -> bytes:
    """A truth sample as its payload."""
    return TRUTH.pack(TRUTH_MAGIC, TRUTH_VERSION, TRUTH.size, t_board_us & _U64, *x)


def decode_truth(data: bytes | bytearray | memoryview) -> Truth:
    """A sim_truth payload; :class:`PublishFormatError` if it is not one of a known version."""
    _check_head(data, TRUTH_MAGIC, (TRUTH_VERSION,), "sim_truth", TRUTH.size)
    _, _, _, t, *x = TRUTH.unpack_from(data, 0)
    return Truth(t_board_us=t, x=tuple(x))  # type: ignore[arg-type]


# -- JSON payloads -----------------------------------------------------------------------------


def _strict(o: Any) -> Any:
    """``o`` as strict JSON values: non-finite floats become None, tuples and arrays lists,
    enums their names."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, enum.Enum):
        return o.name
    if isinstance(o, bool | int | str) or o is None:
        return o
    if isinstance(o, Mapping):
        return {str(k): _strict(v) for k, v in o.items()}
    if hasattr(o, "tolist"):
        return _strict(o.tolist())
    if isinstance(o, list | tuple):
        return [_strict(v) for v in o]
    if hasattr(o, "name"):
        return o.name
    return str(o)


def _dump(doc: Mapping[str, Any]) -> bytes:
    return json.dumps(_strict(doc), allow_nan=False, separators=(",", ":")).encode()


def _load(data: bytes | bytearray | memoryview, fmt: str, versions: tuple[int, ...]
          ) -> dict[str, Any]:
    try:
        doc = json.loads(bytes(data))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PublishFormatError(f"{fmt}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise PublishFormatError(f"not a {fmt} document")
    if doc.get("version") not in versions:
        raise PublishFormatError(f"{fmt} version {doc.get('version')!r}, this reader knows "
                                 f"{', '.join(map(str, versions))}: update psn_daemon on one side")
    return doc


@dataclass(frozen=True)
class HealthReport:
    """The daemon's health (:mod:`psn_daemon.daemon.health`) and its status document.

    :param t_host_ns: host time of the report, ns.
    :param health: the overall :class:`~psn_daemon.messages.Health`.
    :param reasons: why it is not OK (empty when OK).
    :param status: the status document ``psn-daemon status`` prints (None where not known),
        with non-finite numbers as None.
    """

    t_host_ns: int
    health: Health
    reasons: tuple[str, ...] = ()
    status: Mapping[str, Any] | None = field(default=None, compare=False)


def encode_health(h: HealthReport) -> bytes:
    """A :class:`HealthReport` as its JSON payload."""
    return _dump({"format": HEALTH_FORMAT, "version": HEALTH_VERSION, "t_host_ns": h.t_host_ns,
                  "health": h.health.name, "reasons": list(h.reasons), "status": h.status})


def decode_health(data: bytes | bytearray | memoryview) -> HealthReport:
    """A health payload; :class:`PublishFormatError` if it is not one of a known version."""
    doc = _load(data, HEALTH_FORMAT, (HEALTH_VERSION,))
    try:
        return HealthReport(t_host_ns=int(doc["t_host_ns"]), health=Health[doc["health"]],
                            reasons=tuple(str(r) for r in doc["reasons"]), status=doc["status"])
    except (KeyError, TypeError, ValueError) as exc:
        raise PublishFormatError(f"{HEALTH_FORMAT}: missing or bad member {exc}") from None


@dataclass(frozen=True)
class SensorPose:
    """One sensor's mounting pose in the gripper frame G.

    :param name: the sensor's name in the config.
    :param x_mm, y_mm: centre of its face, mm.
    :param alpha_rad: direction of its line of sight, rad, counter-clockwise from G's x-axis.
    """

    name: str
    x_mm: float
    y_mm: float
    alpha_rad: float


@dataclass(frozen=True)
class DeviceInfo:
    """What a subscriber needs to lay a device out: its name, versions, sensors and object.

    :param device: the device name (``psn/<device>/...``).
    :param psn_version: the daemon's package version.
    :param formats: format version per topic (:data:`FORMAT_VERSIONS`).
    :param sensors: the sensors, in the order of every per-sensor field.
    :param object: the object's config section (``radius`` in mm, ...).
    :param source: where the config came from (a path or ``<memory>``).
    :param config_yaml: the config's YAML text ("" where not known).
    """

    device: str
    psn_version: str
    formats: Mapping[str, int]
    sensors: tuple[SensorPose, ...]
    object: Mapping[str, Any]
    source: str = ""
    config_yaml: str = field(default="", compare=False)

    @property
    def sensor_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sensors)


def info_from_config(cfg: Any, device: str) -> DeviceInfo:
    """The :class:`DeviceInfo` of a loaded :class:`~psn_daemon.config.types.PsnConfig`."""
    from dataclasses import asdict

    from psn_daemon import __version__

    return DeviceInfo(device=check_device(device), psn_version=__version__,
                      formats=dict(FORMAT_VERSIONS),
                      sensors=tuple(SensorPose(s.name, float(s.x), float(s.y), float(s.alpha))
                                    for s in cfg.sensors),
                      object=_strict(asdict(cfg.object)), source=str(cfg.source),
                      config_yaml=cfg.text or "")


def encode_info(info: DeviceInfo) -> bytes:
    """A :class:`DeviceInfo` as its JSON payload."""
    return _dump({"format": INFO_FORMAT, "version": INFO_VERSION, "device": info.device,
                  "psn_version": info.psn_version, "formats": dict(info.formats),
                  "sensors": [{"name": s.name, "x_mm": s.x_mm, "y_mm": s.y_mm,
                               "alpha_rad": s.alpha_rad} for s in info.sensors],
                  "object": dict(info.object), "source": info.source,
                  "config_yaml": info.config_yaml})


def decode_info(data: bytes | bytearray | memoryview) -> DeviceInfo:
    """An info payload; :class:`PublishFormatError` if it is not one of a known version."""
    doc = _load(data, INFO_FORMAT, (INFO_VERSION,))
    try:
        sensors = tuple(SensorPose(str(s["name"]), float(s["x_mm"]), float(s["y_mm"]),
                                   float(s["alpha_rad"])) for s in doc["sensors"])
        return DeviceInfo(device=check_device(doc["device"]), psn_version=str(doc["psn_version"]),
                          formats={str(k): int(v) for k, v in doc["formats"].items()},
                          sensors=sensors, object=dict(doc["object"]),
                          source=str(doc.get("source", "")),
                          config_yaml=str(doc.get("config_yaml", "")))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise PublishFormatError(f"{INFO_FORMAT}: missing or bad member {exc}") from None
