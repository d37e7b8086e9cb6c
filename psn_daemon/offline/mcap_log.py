"""Read the daemon's MCAP raw logs (written by :mod:`psn_daemon.sinks.recorder`).

Files are read with mcap's streaming reader, record by record, because that is the one reader
that recovers a file cut off by a crash: it yields every complete chunk and then stops at the
truncation (counted in :attr:`LogFile.truncated` and logged once), where the seeking reader
would refuse the whole file. A rotated recording is several files; :func:`order_files` puts
them back in order by their recorded session and index.

Times: ``t_host_ns`` is the daemon's ``time.monotonic_ns()`` receive time, exactly as its loop
saw it (the MCAP ``publish_time``).
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from psn_daemon.client import StreamEstimate, decode
from psn_daemon.errors import InputError
from psn_daemon.sinks.recorder import (
    ATTACHMENT_CONFIG,
    META_CONFIG,
    META_RECORDING,
    RECORDING_FORMAT,
    TOPIC_ESTIMATE,
    TOPIC_RAW,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LogMessage:
    """One recorded message: its topic, the host receive time (ns, monotonic) and its bytes."""

    topic: str
    t_host_ns: int
    data: bytes


@dataclass(frozen=True)
class LogHeader:
    """What a file says about itself (from its leading metadata records).

    :param session: id shared by all files of one recording (rotation).
    :param index: the file's number within the recording (0, 1, ...).
    :param config_text: the YAML of the config the daemon ran with ("" if not recorded).
    :param config_source: the path that config was loaded from.
    :param clock_offset_ns: wall minus monotonic clock at the start of the recording, ns.
    """

    path: Path
    session: str
    index: int
    config_text: str
    config_source: str
    clock_offset_ns: int
    started_utc: str


@dataclass
class LogFile:
    """Iterate one file's messages; :attr:`truncated` is set once iteration hit a cut-off end."""

    path: Path
    truncated: bool = False
    n_messages: int = 0
    _topics: dict[int, str] = field(default_factory=dict, repr=False)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Messages in file order (the order the daemon received them), optionally filtered."""
        wanted = set(topics) if topics is not None else None
        for rec in _records(self):
            if isinstance(rec, Channel):
                self._topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                topic = self._topics.get(rec.channel_id)
                if topic is None:
                    raise InputError(f"{self.path}: message on unknown channel {rec.channel_id}")
                if wanted is None or topic in wanted:
                    self.n_messages += 1
                    yield LogMessage(topic, rec.publish_time, bytes(rec.data))


def _records(lf: LogFile) -> Iterator[object]:
    try:
        f = open(lf.path, "rb")  # noqa: SIM115 — closed in finally; generator-scoped
    except OSError as exc:
        raise InputError(f"{lf.path}: cannot open recording ({exc.strerror or exc})") from exc
    n = 0
    try:
        try:
            for rec in StreamReader(f).records:
                n += 1
                yield rec
        except (McapError, struct.error, ValueError, EOFError) as exc:
            # McapError (EndOfFile...) at a cut-off end; struct.error / ValueError from a record
            # whose bytes stop short or are garbled.
            if n == 0:
                raise InputError(f"{lf.path}: not an MCAP file ({type(exc).__name__}: {exc})"
                                 ) from exc
            if not lf.truncated:
                lf.truncated = True
                log.warning("%s: recording ends early (%s: %s), probably cut off by a crash; "
                            "read everything up to its last complete chunk", lf.path,
                            type(exc).__name__, exc)
    finally:
        f.close()


def read_header(path: str | Path) -> LogHeader:
    """The file's metadata and config, read from its start (works on truncated files).

    :raises InputError: not an MCAP file, or not one written by psn.
    """
    p = Path(path)
    meta: dict[str, dict[str, str]] = {}
    attachment: str | None = None
    for rec in _records(LogFile(p)):
        if isinstance(rec, Metadata):
            meta[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Attachment) and rec.name == ATTACHMENT_CONFIG:
            attachment = rec.data.decode("utf-8", errors="replace")
        elif isinstance(rec, Schema | Channel | Message):
            break  # the recorder writes metadata and attachments before anything else
    rm = meta.get(META_RECORDING)
    if rm is None:
        raise InputError(f"{p}: not a psn recording (no {META_RECORDING!r} metadata)")
    if rm.get("format") != RECORDING_FORMAT:
        raise InputError(f"{p}: recording format {rm.get('format')!r}, this psn reads "
                         f"{RECORDING_FORMAT!r}")
    cm = meta.get(META_CONFIG, {})
    text = cm.get("yaml") or attachment or ""
    try:
        return LogHeader(path=p, session=rm.get("session", ""), index=int(rm.get("index", "0")),
                         config_text=text, config_source=cm.get("source", ""),
                         clock_offset_ns=int(rm.get("clock_offset_ns", "0")),
                         started_utc=rm.get("started_utc", ""))
    except ValueError as exc:
        raise InputError(f"{p}: malformed {META_RECORDING!r} metadata ({exc})") from exc


def order_files(paths: Iterable[str | Path]) -> list[LogHeader]:
    """Headers of ``paths`` in recording order: by session start, then rotation index.

    Files of several sessions are allowed (they replay one after the other, oldest first).

    :raises InputError: a file is given twice, or two files claim the same session and index.
    """
    headers = [read_header(p) for p in paths]
    seen: dict[tuple[str, int], Path] = {}
    for h in headers:
        key = (h.session, h.index)
        if key in seen:
            raise InputError(f"{h.path} and {seen[key]} are both file {h.index} of recording "
                             f"{h.session}")
        seen[key] = h.path
    ordered = sorted(headers, key=lambda h: (h.started_utc, h.session, h.index))
    if [h.path for h in ordered] != [h.path for h in headers]:
        log.info("replaying files in recorded order: %s", ", ".join(str(h.path) for h in ordered))
    by_session: dict[str, list[int]] = {}
    for h in ordered:
        by_session.setdefault(h.session, []).append(h.index)
    for s, idx in by_session.items():
        if idx != list(range(idx[0], idx[0] + len(idx))):
            log.warning("recording %s: files %s given; some rotated files are missing", s, idx)
    return ordered


def iter_messages(paths: Iterable[str | Path], topics: Iterable[str] | None = None
                  ) -> Iterator[LogMessage]:
    """Messages of several files in recording order (see :func:`order_files`)."""
    wanted = tuple(topics) if topics is not None else None
    for h in order_files(paths):
        yield from LogFile(h.path).messages(wanted)


def iter_raw(paths: Iterable[str | Path]) -> Iterator[LogMessage]:
    """The raw byte chunks, as received, with their receive times."""
    return iter_messages(paths, (TOPIC_RAW,))


def iter_estimates(paths: Iterable[str | Path]) -> Iterator[StreamEstimate]:
    """The estimates the live daemon published, decoded (``t_send_ns`` is 0 in a recording)."""
    for m in iter_messages(paths, (TOPIC_ESTIMATE,)):
        yield decode(m.data)
