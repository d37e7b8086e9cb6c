"""Raw log: every received byte chunk, every estimate and the config, written to MCAP files.

Layout of a file (details in docs/recording.md)::

    metadata   "psn.recording"  session id, file index, clock offset, versions
    metadata   "psn.config"     {"yaml": <PsnConfig.text>, "source": <path>}
    attachment "config.yaml"    the same YAML text
    channel    /psn/raw         wire bytes exactly as the daemon received them (per read)
    channel    /psn/estimate    the controller-stream datagram of each estimate
                                     (docs/controller-stream.md)
    channel    /psn/estimate_json  the same estimate as JSON with a jsonschema schema
                                     (:data:`ESTIMATE_SCHEMA`), which generic MCAP tools
                                     (Foxglove, ``mcap cat --json``) decode and plot
    channel    /psn/event       JSON {"t_board_us", "level", "text"}
    channel    /psn/truth       simulator truth: u64 t_board_us + 5 f64 (SIM_TRUTH only)
    channel    /psn/resync      empty message: the loop reset the pipeline (a new connection)
    channel    /psn/config      YAML text of a config the loop switched its filter tuning to (SIGHUP)

Every message's ``publish_time`` is the host's ``time.monotonic_ns()`` receive time exactly as the
loop saw it (so that replay reproduces the loop bit for bit); ``log_time`` is the same instant
on the wall clock (``publish_time + clock_offset_ns``) so that MCAP tools show real dates.

The real-time loop only appends to a deque; a background thread polls it every 10 ms
and owns the file (it makes an estimate's JSON from its datagram, never the loop). The MCAP
Writer is not exception-safe, so every value is checked before a Writer call, and a write
error (disk full...) stops the recorder with one logged error and counted drops instead of a
corrupt file.
The thread closes the chunk in progress every ``flush_s`` seconds, so a crash of the daemon loses
at most that much; such a file is read back by :mod:`psn_daemon.offline.mcap_log`. Past
``rotate_mb`` the file is finished and a new one started with everything registered again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import logging
import math
import struct
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from psn_daemon import __version__ as psn_version
from psn_daemon.client import DATAGRAM, VERSION, decode
from psn_daemon.config.record import RecordConfig, check_template
from psn_daemon.errors import ConfigError
from psn_daemon.messages import Estimate, EstimateFlag, ObjectClass, TrackState
from psn_daemon.sinks.base import Sink
from psn_daemon.sinks.udp_stream import DatagramPacker

log = logging.getLogger(__name__)

TOPIC_RAW = "/psn/raw"
TOPIC_ESTIMATE = "/psn/estimate"
TOPIC_ESTIMATE_JSON = "/psn/estimate_json"
TOPIC_EVENT = "/psn/event"
TOPIC_TRUTH = "/psn/truth"
TOPIC_RESYNC = "/psn/resync"
TOPIC_CONFIG = "/psn/config"
META_RECORDING = "psn.recording"
META_CONFIG = "psn.config"
ATTACHMENT_CONFIG = "config.yaml"
PROFILE = "psn"
#: Recording layout version (metadata ``psn.recording.format``); readers check it.
RECORDING_FORMAT = "1"
TRUTH = struct.Struct("<Q5d")

_U32 = 0xFFFFFFFF
_U64 = 1 << 64
_FLAGS = tuple(f for f in EstimateFlag if f.value)
_STATE_KEYS = ("q1_mm", "q1_dot_mm_s", "q2_mm", "q2_dot_mm_s", "lambda")
_NUM = {"type": ["number", "null"]}
#: JSON schema of :data:`TOPIC_ESTIMATE_JSON` messages (non-finite numbers are ``null``).
ESTIMATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "psn.Estimate",
    "description": "One EKF estimate of the object in the gripper frame G (mm, s; lambda "
                   "dimensionless), as the controller stream carries it.",
    "type": "object",
    "properties": {
        "index": {"type": "integer", "description": "estimate number in the daemon's output"},
        "seq": {"type": "integer", "description": "the SAMPLES frame's board sequence number"},
        "t_board_us": {"type": "integer", "description": "board time, µs (unwrapped)"},
        "t_host_ns": {"type": "integer", "description": "host receive time, ns, monotonic"},
        "x": {"type": "object", "properties": {k: _NUM for k in _STATE_KEYS},
              "description": "state [q1 mm, q1_dot mm/s, q2 mm, q2_dot mm/s, lambda]"},
        "sigma": {"type": "object", "properties": {k: _NUM for k in _STATE_KEYS},
                  "description": "square roots of P's diagonal, in the state's units"},
        "P": {"type": "array", "items": _NUM, "minItems": 25, "maxItems": 25,
              "description": "5x5 covariance, row-major"},
        "nis": {**_NUM, "description": "normalised innovation squared (null: no update)"},
        "n_used": {"type": "integer", "description": "sensors used in the update"},
        "health": {"type": "string", "enum": ["OK", "WARN", "ERROR", "STALE"]},
        "flags": {"type": "integer", "description": "EstimateFlag bits"},
        "flag_names": {"type": "array", "items": {"type": "string"}},
        "track": {"type": ["string", "null"], "enum": [*(s.name for s in TrackState), None],
                  "description": "the supervisor's track state; x and P are a lock only when "
                                 "TRACKING (NaN, i.e. null, while NO_OBJECT; the last lock, "
                                 "frozen, while LOST); null for a datagram of stream format 1 "
                                 "or 2, which has none"},
        "track_age_s": {**_NUM, "description": "board time spent in that state, s"},
        "object_class": {"type": "string", "enum": [c.name for c in ObjectClass],
                         "description": "what the object was recognised as (UNKNOWN unless "
                                        "TRACKING; UNKNOWN before stream format 4)"},
        "object_p": {**_NUM, "description": "probability of the most probable object model"},
        "size": {**_NUM, "description": "a cylinder's radius, mm, or a surface's orientation, "
                                        "rad (null when UNKNOWN)"},
        "size_sigma": {**_NUM, "description": "its sigma, same unit"},
    },
    "required": ["index", "seq", "t_board_us", "x", "P", "health", "flags", "track"],
}


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def estimate_json(datagram: bytes) -> bytes:
    """The JSON message of one recorded estimate datagram (see :data:`ESTIMATE_SCHEMA`)."""
    e = decode(datagram)
    x = e.x.tolist()
    p = e.P.ravel().tolist()
    doc = {
        "index": e.index, "seq": e.seq, "t_board_us": e.t_board_us, "t_host_ns": e.t_host_ns,
        "x": {k: _finite(v) for k, v in zip(_STATE_KEYS, x, strict=True)},
        "sigma": {k: _finite(math.sqrt(v)) if v >= 0 else None
                  for k, v in zip(_STATE_KEYS, p[::6], strict=True)},
        "P": [_finite(v) for v in p], "nis": _finite(e.nis), "n_used": e.n_used,
        "health": e.health.name, "flags": int(e.flags),
        "flag_names": [f.name for f in _FLAGS if int(e.flags) & f.value],
        "track": None if e.track is None else e.track.name, "track_age_s": _finite(e.track_age_s),
        "object_class": e.object_class.name, "object_p": _finite(e.object_p),
        "size": _finite(e.size), "size_sigma": _finite(e.size_sigma),
    }
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()


#: the writer thread looks for queued messages this often, s
POLL_S = 0.01
#: messages written between two yields of the GIL
SLICE = 16


def _compression(name: str) -> CompressionType:
    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE}[name]


def file_name(template: str, start: _dt.datetime, index: int) -> Path:
    """The path of file number ``index`` of a recording that started at ``start`` (UTC)."""
    name = template.format(time=start.strftime("%Y%m%d-%H%M%S"), index=index)
    if "{index" not in template and index > 0:
        p = Path(name)
        return p.with_name(f"{p.stem}_{index:03d}{p.suffix}")
    return Path(name)


class McapRecorder(Sink):
    """Sink writing the raw log; see the module docstring.

    :param cfg: the recorder settings (``path`` is a template, see :func:`file_name`).
    :param config_text: the YAML of the config in use (``PsnConfig.text``), stored in every file.
    :param config_source: where that YAML came from (a path), stored alongside.
    :param max_queue: messages held while the disk is slow; beyond that they are dropped
        (counted in :attr:`n_dropped`, logged once).
    :raises ConfigError: the first file cannot be created.
    """

    name = "recorder"

    def __init__(self, cfg: RecordConfig, config_text: str = "", config_source: str = "",
                 *, max_queue: int = 500_000) -> None:
        check_template(cfg.path)
        self.cfg = cfg
        self._config_text = str(config_text)  # MCAP metadata values must be str
        self._config_source = str(config_source)
        self.session = uuid.uuid4().hex
        self.start = _dt.datetime.now(_dt.UTC)
        # Wall minus monotonic, ns: log_time = publish_time + offset. Fixed for the recording.
        self.clock_offset_ns = time.time_ns() - time.monotonic_ns()
        self._q: deque[tuple[str, int, bytes]] = deque()
        self._max_queue = max_queue
        self._stop = threading.Event()
        self._packer = DatagramPacker()
        self.n_raw = 0
        self.n_estimates = 0
        self.n_dropped = 0
        self.n_rejected = 0
        self.files: list[Path] = []
        self.failed: str | None = None
        self._warned: set[str] = set()
        self._closed = False
        self._index = 0
        self._f: IO[bytes] | None = None
        self._w: Any = None
        self._seq: dict[int, int] = {}
        self._open_file()  # in the caller's thread, so a bad path fails at start-up, clearly
        self._thread = threading.Thread(target=self._run, name="psn-recorder", daemon=True)
        self._thread.start()

    # -- loop-side hooks: validate and enqueue only --------------------------------------------

    def on_raw(self, wire: bytes, t_host_ns: int) -> None:
        if not isinstance(wire, bytes):
            wire = bytes(wire)  # the caller may reuse its buffer
        if not (isinstance(t_host_ns, int) and 0 <= t_host_ns < _U64):
            self._reject(f"raw chunk with a bad receive time {t_host_ns!r}")
            return
        self._put((TOPIC_RAW, t_host_ns, wire))

    def on_estimate(self, est: Estimate, detail: object = None) -> None:
        t = est.t_host_ns
        if not (isinstance(t, int) and 0 <= t < _U64):
            self._reject(f"estimate with a bad receive time {t!r}")
            return
        self._put((TOPIC_ESTIMATE, t, bytes(self._packer.pack(est, 0))))

    def on_event(self, t_board_us: int | None, level: str, text: str) -> None:
        payload = json.dumps({"t_board_us": t_board_us, "level": str(level), "text": str(text)})
        self._put((TOPIC_EVENT, time.monotonic_ns(), payload.encode()))

    def on_truth(self, t_board_us: int, x_true: NDArray[np.float64]) -> None:
        try:
            data = TRUTH.pack(int(t_board_us) % _U64, *np.asarray(x_true, dtype=float).reshape(5))
        except (ValueError, TypeError, struct.error) as exc:
            self._reject(f"truth sample not packable ({exc})")
            return
        self._put((TOPIC_TRUTH, time.monotonic_ns(), data))

    def on_resync(self, t_host_ns: int) -> None:
        """The loop called ``Pipeline.resync()`` (a reconnect); replay repeats it at this point."""
        self._put((TOPIC_RESYNC, int(t_host_ns) % _U64, b""))

    def on_reconfig(self, t_host_ns: int, cfg: Any) -> None:
        """The loop swapped its filter tuning (``Pipeline.set_filter_config``, SIGHUP) to ``cfg``
        (a PsnConfig); its YAML is recorded so that replay swaps at the same point."""
        self._put((TOPIC_CONFIG, int(t_host_ns) % _U64, str(getattr(cfg, "text", "")).encode()))

    def _put(self, item: tuple[str, int, bytes]) -> None:
        if self._closed or self.failed is not None:
            self.n_dropped += 1
            return
        if len(self._q) < self._max_queue:
            self._q.append(item)  # atomic; no wake-up of the writer (see _run)
        else:
            self.n_dropped += 1
            self._warn_once("full", f"recorder queue full ({self._max_queue} messages): the disk "
                                    "is too slow; dropping and counting (n_dropped)")

    def _reject(self, why: str) -> None:
        self.n_rejected += 1
        self._warn_once(why.split(" ")[0] + why.split(" ")[-1], f"recorder: skipped {why}")

    def _warn_once(self, key: str, msg: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg)

    # -- writer thread --------------------------------------------------------------------------

    def _run(self) -> None:
        # The writer polls instead of being woken per message: a wake-up per frame would put a
        # thread switch (and the writer's GIL time) right inside the loop's processing of every
        # frame. Polling at POLL_S runs it at instants unrelated to the frames, and it yields
        # the GIL every SLICE messages so that a frame arriving meanwhile waits little.
        flush_s = self.cfg.flush_s
        next_flush = time.monotonic() + flush_s
        rotate = self.cfg.rotate_bytes
        q = self._q
        while True:
            stopping = self._stop.wait(POLL_S)
            while True:
                # The flush (and the rotation) is also due while a long backlog drains, so a
                # file never grows much past rotate_mb however far behind the writer is.
                if self.failed is None and time.monotonic() >= next_flush:
                    next_flush = time.monotonic() + flush_s
                    try:
                        self._w.flush()
                        if rotate and self._f is not None and self._f.tell() >= rotate:
                            self._rotate()
                    except Exception as exc:
                        self._fail(exc)
                if not q:
                    break
                for _ in range(min(SLICE, len(q))):
                    item = q.popleft()
                    if self.failed is None:
                        try:
                            self._write(*item)
                        except Exception as exc:  # the file is in an unknown state: stop it
                            self._fail(exc)
                time.sleep(0)  # let the real-time loop have the GIL
            if stopping and not q:
                break
        if self.failed is None:
            try:
                self._finish_file(final=True)
            except Exception as exc:
                self._fail(exc)

    def _write(self, topic: str, t_host_ns: int, data: bytes) -> None:
        ch = self._channels[topic]
        log_time = t_host_ns + self.clock_offset_ns
        if not 0 <= log_time < _U64:
            log_time = t_host_ns  # clock offset unusable (clock set back before 1970): keep order
        seq = self._seq.get(ch, 0)
        self._seq[ch] = (seq + 1) & _U32
        self._w.add_message(channel_id=ch, log_time=log_time, data=data,
                            publish_time=t_host_ns, sequence=seq)
        if topic is TOPIC_RAW:
            self.n_raw += 1
        elif topic is TOPIC_ESTIMATE:
            self.n_estimates += 1
            ch = self._channels[TOPIC_ESTIMATE_JSON]
            seq = self._seq.get(ch, 0)
            self._seq[ch] = (seq + 1) & _U32
            self._w.add_message(channel_id=ch, log_time=log_time, data=estimate_json(data),
                                publish_time=t_host_ns, sequence=seq)

    def _fail(self, exc: BaseException) -> None:
        self.failed = f"{type(exc).__name__}: {exc}"
        log.error("recorder stopped: writing %s failed (%s); the file is readable up to its last "
                  "complete chunk; further messages are dropped and counted",
                  self.files[-1] if self.files else "?", self.failed)
        f, self._f, self._w = self._f, None, None
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()

    # -- files ----------------------------------------------------------------------------------

    def _open_file(self) -> None:
        path = file_name(self.cfg.path, self.start, self._index)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            f = open(path, "xb")  # noqa: SIM115 — closed in _finish_file / _fail
        except FileExistsError:
            raise ConfigError(f"recording file {path} exists already; not overwriting it",
                              key="record.path") from None
        except OSError as exc:
            raise ConfigError(f"cannot create recording file {path} ({exc.strerror or exc})",
                              key="record.path") from exc
        w = Writer(f, chunk_size=self.cfg.chunk_kb * 1024,
                   compression=_compression(self.cfg.compression))
        w.start(profile=PROFILE, library=f"psn_daemon/{psn_version}")
        w.add_metadata(META_RECORDING, {
            "format": RECORDING_FORMAT,
            "session": self.session,
            "index": str(self._index),
            "started_utc": self.start.isoformat(),
            "clock_offset_ns": str(self.clock_offset_ns),
            "stream_format_version": str(VERSION),
        })
        w.add_metadata(META_CONFIG, {"yaml": self._config_text, "source": self._config_source})
        now = time.time_ns()
        w.add_attachment(create_time=now, log_time=now, name=ATTACHMENT_CONFIG,
                         media_type="application/yaml", data=self._config_text.encode("utf-8"))
        s_raw = w.register_schema("psn.WireBytes", "", b"")
        s_est = w.register_schema("psn.StreamDatagram", "x-struct",
                                  f"{DATAGRAM.format} (psn controller stream, version {VERSION})".encode())
        s_json = w.register_schema("psn.Estimate", "jsonschema",
                                   json.dumps(ESTIMATE_SCHEMA).encode())
        s_evt = w.register_schema("psn.Event", "jsonschema", json.dumps({
            "type": "object", "properties": {"t_board_us": {"type": ["integer", "null"]},
                                             "level": {"type": "string"},
                                             "text": {"type": "string"}}}).encode())
        s_tru = w.register_schema("psn.Truth", "x-struct", TRUTH.format.encode())
        s_rsy = w.register_schema("psn.Resync", "", b"")
        s_cfg = w.register_schema("psn.Config", "", b"")
        self._channels = {
            TOPIC_RAW: w.register_channel(TOPIC_RAW, "psn-wire", s_raw,
                                          {"content": "COBS-framed bytes as read, per read"}),
            TOPIC_ESTIMATE: w.register_channel(TOPIC_ESTIMATE, "x-struct", s_est),
            TOPIC_ESTIMATE_JSON: w.register_channel(TOPIC_ESTIMATE_JSON, "json", s_json),
            TOPIC_EVENT: w.register_channel(TOPIC_EVENT, "json", s_evt),
            TOPIC_TRUTH: w.register_channel(TOPIC_TRUTH, "x-struct", s_tru),
            TOPIC_RESYNC: w.register_channel(TOPIC_RESYNC, "", s_rsy),
            TOPIC_CONFIG: w.register_channel(TOPIC_CONFIG, "yaml", s_cfg),
        }
        self._seq = {}
        self._f, self._w = f, w
        self.files.append(path)
        log.info("recording to %s", path)

    def _finish_file(self, final: bool = False) -> None:
        if self._w is None or self._f is None:
            return
        if final:
            self._w.add_metadata(f"{META_RECORDING}.end", {
                "raw_chunks": str(self.n_raw), "estimates": str(self.n_estimates),
                "dropped": str(self.n_dropped), "rejected": str(self.n_rejected)})
        self._w.finish()
        self._f.close()
        self._f, self._w = None, None

    def _rotate(self) -> None:
        self._finish_file()
        self._index += 1
        self._open_file()

    # -- lifecycle ------------------------------------------------------------------------------

    def close(self) -> None:
        """Write everything queued, finish the file; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join()
        if self.n_dropped or self.n_rejected:
            log.warning("recorder: %d messages dropped, %d rejected", self.n_dropped, self.n_rejected)
        log.info("recorder closed: %d raw chunks, %d estimates in %s", self.n_raw, self.n_estimates,
                 ", ".join(str(p) for p in self.files))


def create(cfg: Any, args: Any = None) -> McapRecorder | None:
    """Registry factory: the recorder if ``record.enabled`` or ``args.record`` (a path) is set.

    ``--record PATH``: a path ending in ``/`` or naming a directory puts files named by the
    default template there; otherwise PATH is the template itself (``{time}``/``{index}``
    optional; rotated files get ``_001``... before the suffix).
    """
    rc: RecordConfig = cfg.sections.get("record") or RecordConfig()
    override = getattr(args, "record", None)
    if override:
        path = str(override)
        if path.endswith("/") or Path(path).is_dir():
            path = str(Path(path) / Path(RecordConfig().path).name)
        try:
            check_template(path)
        except ValueError as exc:
            raise ConfigError(str(exc), key="--record") from None
        rc = dataclasses.replace(rc, enabled=True, path=path)
    if not rc.enabled:
        return None
    source = str(cfg.source)
    if Path(source).is_file():
        source = str(Path(source).resolve())  # so that replay elsewhere finds its calibration file
    return McapRecorder(rc, config_text=cfg.text, config_source=source)
