"""The ``record:`` config section: the raw MCAP log of every received frame.

YAML::

    record:
      enabled: false                               # default false; `run --record PATH` enables
      path: recordings/psn-{time}-{index:03d}.mcap  # default; relative to the working directory
      rotate_mb: 256                               # start a new file past this size, MiB; 0 = never
      chunk_kb: 256                                # MCAP chunk size (uncompressed), KiB
      flush_s: 1.0                                 # close the current chunk at least this often, s
      compression: zstd                            # zstd, lz4 or none

``path`` is a template: ``{time}`` is the UTC start of the recording (``YYYYmmdd-HHMMSS``) and
``{index}`` the file's number in the rotation (0, 1, ...). A template without ``{index}`` gets
``_001``, ``_002``... inserted before the suffix from the second file on. A crash loses at most
the chunk being written: about ``flush_s`` seconds of data. The format is in docs/recording.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the YAML loader; `psn-daemon run --help` imports this module for its options
    from psn_daemon.config.validate import Node

log = logging.getLogger(__name__)

DEFAULT_RECORD_PATH = "recordings/psn-{time}-{index:03d}.mcap"


@dataclass(frozen=True)
class RecordConfig:
    """Recorder settings. Sizes in MiB/KiB as named, times in s."""

    enabled: bool = False
    path: str = DEFAULT_RECORD_PATH
    rotate_mb: float = 256.0
    chunk_kb: int = 256
    flush_s: float = 1.0
    compression: str = "zstd"

    @property
    def rotate_bytes(self) -> int:
        """Rotation threshold in bytes; 0 means never rotate."""
        return int(self.rotate_mb * 1024 * 1024)


def check_template(template: str) -> None:
    """Raise ValueError unless ``template`` formats with ``time`` and ``index`` only."""
    try:
        template.format(time="20000101-000000", index=0)
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(
            f"path template {template!r} may only use {{time}} and {{index}} ({exc!r})") from None


def parse_record(node: Node) -> RecordConfig:
    """Parse the ``record:`` section (absent gives the defaults: recording off)."""
    if node.value is None:
        return RecordConfig()
    f = node.mapping(optional=("enabled", "path", "rotate_mb", "chunk_kb", "flush_s", "compression"))
    d = RecordConfig()
    enabled = f.get("enabled").as_bool() if "enabled" in f else d.enabled
    path = f.get("path").as_str() if "path" in f else d.path
    try:
        check_template(path)
    except ValueError as exc:
        raise f.get("path").error(str(exc)) from None
    rotate = f.get("rotate_mb").as_float(lo=0.0, unit="MiB") if "rotate_mb" in f else d.rotate_mb
    if 0 < rotate < 1:
        raise f.get("rotate_mb").error(f"expected 0 (never rotate) or at least 1 MiB, got {rotate}")
    chunk = f.get("chunk_kb").as_int(lo=4, hi=65536) if "chunk_kb" in f else d.chunk_kb
    flush = (f.get("flush_s").as_float(lo=0.0, lo_open=True, unit="s") if "flush_s" in f
             else d.flush_s)
    comp = (f.get("compression").as_str(choices=("zstd", "lz4", "none")) if "compression" in f
            else d.compression)
    return RecordConfig(enabled=enabled, path=path, rotate_mb=rotate, chunk_kb=chunk,
                        flush_s=flush, compression=comp)


def add_run_arguments(parser: Any) -> None:
    """``psn-daemon run --record PATH`` (registered in ``sinks.registry.SINK_ARGUMENTS``)."""
    parser.add_argument(
        "--record", default=None, metavar="PATH",
        help="record the raw log (MCAP) whatever record.enabled says: a file name template "
             "({time}, {index}) or a directory ending in '/' (default names inside)")
