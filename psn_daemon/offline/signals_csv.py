"""CSV files of calibrated signals (input) and of estimates (output). I/O only, no maths.

Signals (read by ``psn-daemon estimate``), see docs/filter.md § Offline estimation::

    t,s1,s2,s3,s4            header: the time column t (s) and one column per sensor name
    0.000,101.2,98.7,,97.1   calibrated signal h of eq. (1), mV; an empty cell = no sample

Columns may come in any order; every sensor of the config must have exactly one column and no
other column is allowed. Every error is an :class:`~psn_daemon.errors.InputError` naming the
file and the line.

Two readers accept the same files, with the same values and the same errors:
:func:`iter_signals` checks row by row with the :mod:`csv` module; :func:`iter_signal_blocks`
parses blocks of :data:`BLOCK_BYTES` with :func:`numpy.loadtxt` and hands any block it cannot vouch
for (quotes, lone CR line ends, characters other than digits, signs, ``.``, ``e``, commas and
blanks, or any error) to the row reader from that block's first line on, so the row reader
alone decides what is accepted and words every error. Both parse numbers with CPython's
``PyOS_string_to_double``, so a cell gives the same float either way.

Estimates (written by ``psn-daemon estimate``, and by ``replay --output``)::

    t,q1,q1_dot,q2,q2_dot,lambda,var_q1,...,var_lambda,nis,n_used,track,track_age_s,
    object_class,object_p,size,size_sigma

``track`` is the supervisor's :class:`~psn_daemon.messages.TrackState` as its number (0
NO_OBJECT, 1 ACQUIRING, 2 TRACKING, 3 LOST) and ``track_age_s`` the time in it (s).
``object_class`` is the recognised :class:`~psn_daemon.messages.ObjectClass` as its number (0
UNKNOWN, 1 CYLINDER, 2 PLANE, 3 CORNER), ``object_p`` the most probable model's probability,
``size`` and ``size_sigma`` a cylinder's radius (mm) or a surface's orientation (rad). Floats are
written with ``repr`` (the shortest text that reads back to the same float; ``nan`` where the
state has none, as while NO_OBJECT).
:class:`EstimateWriter` writes to a temporary file next to the target and renames it over the
target only on success, so a failed run leaves no partial output.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import logging
import math
import os
import re
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, TextIO

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import STATE_NAMES
from psn_daemon.errors import InputError
from psn_daemon.offline.rows_writer import ChildRowWriter, format_rows

log = logging.getLogger(__name__)

TIME_COLUMN = "t"

#: Header of the estimates CSV: board time (s), the state, the diagonal of P, NIS, n_used, the
#: track state's number and the time in it (s), the object class's number, its probability,
#: the size and its sigma (mm or rad).
ESTIMATE_COLUMNS: tuple[str, ...] = (TIME_COLUMN, *STATE_NAMES,
                                     *(f"var_{n}" for n in STATE_NAMES), "nis", "n_used",
                                     "track", "track_age_s", "object_class", "object_p", "size",
                                     "size_sigma")
#: The integer columns of :data:`ESTIMATE_COLUMNS` (0-based): ``n_used``, ``track`` and
#: ``object_class``.
ESTIMATE_INT_COLUMNS: tuple[int, ...] = (ESTIMATE_COLUMNS.index("n_used"),
                                         ESTIMATE_COLUMNS.index("track"),
                                         ESTIMATE_COLUMNS.index("object_class"))

#: Bytes of input per block of :func:`iter_signal_blocks` (about 7 500 rows of 4 sensors):
#: large enough that numpy's per-call cost vanishes, small enough to bound memory for any file
#: and to keep a formatting child process (:class:`EstimateWriter`) busy early.
BLOCK_BYTES = 1 << 18

# A block is parsed in bulk only when it holds nothing but these characters.
_NOT_PLAIN = re.compile(rb"[^0-9eE+\-., \t\n]")
# Empty (or blank) cells, which become "nan" for loadtxt: one after a comma, one at a line start.
_EMPTY_AFTER_COMMA = re.compile(r",[ \t]*(?=,|$)", re.M)
_EMPTY_FIRST = re.compile(r"^[ \t]*,", re.M)
_BLANK_LINE = re.compile(r"^[ \t]+$", re.M)


def _err(path: str | Path, line: int, msg: str) -> InputError:
    return InputError(f"{path}: line {line}: {msg}")


@dataclass(frozen=True)
class _Columns:
    """Where the header put the time and each sensor (0-based cell indices)."""

    time: int
    sensors: tuple[int, ...]
    count: int


@dataclass(frozen=True)
class SignalBlock:
    """Consecutive data rows of a signals CSV: times ``t`` (k,) in s, signals ``y`` (k, m) in mV
    in the order of the sensor names (NaN: no sample), and ``bytes_read``, how far into the file
    the reader has got (for progress)."""

    t: NDArray[np.float64]
    y: NDArray[np.float64]
    bytes_read: int


def _check_names(names: Sequence[str]) -> list[str]:
    if TIME_COLUMN in names:
        raise InputError(f"a sensor is named {TIME_COLUMN!r}, which is the time column's name")
    return list(names)


def iter_signals(path: str | Path, sensor_names: Sequence[str]
                 ) -> Iterator[tuple[int, float, NDArray[np.float64]]]:
    """Yield ``(line, t, y)`` per data row: the row's line number, its time (s) and the signals
    (mV) in the order of ``sensor_names``, NaN where the cell is empty.

    :raises InputError: when the file cannot be read or decoded, the header lacks a sensor or
        the time column, repeats a column or has an unknown one, a row has the wrong number of
        cells, a cell is not a finite number, or the time goes backwards.
    """
    names = _check_names(sensor_names)
    with _open(path) as fh:
        reader = csv.reader(_Lines(iter(fh.readline, b""), path, 0))
        with _csv_errors(reader, path, 0):
            cols = _header(reader, path, names)
            yield from _rows(reader, path, names, cols, 0, -math.inf)


def _open(path: str | Path) -> BinaryIO:
    try:
        return open(path, "rb")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc


class _Lines:
    """The text lines of ``raw`` (byte lines, each ending in LF but the last) for a
    ``csv.reader``, split as a text file opened with ``newline=""`` splits them (at LF, CR LF and
    a lone CR), a UTF-8 BOM dropped from the first line of the file. Undecodable bytes are an
    InputError naming their line (line ``line0`` is the last before ``raw``)."""

    _LONE_CR = re.compile(r"(?<=\r)(?!\n)")

    def __init__(self, raw: Iterator[bytes], path: str | Path, line0: int) -> None:
        self._raw = raw
        self._path = path
        self._line = line0
        self._first = line0 == 0
        self._pending: list[str] = []

    @property
    def pending(self) -> bool:
        """Whether text lines of a byte line already read wait to be returned."""
        return bool(self._pending)

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        if self._pending:
            self._line += 1
            return self._pending.pop(0)
        b = next(self._raw)
        try:
            s = b.decode("utf-8-sig" if self._first else "utf-8")
        except UnicodeDecodeError as exc:
            raise _err(self._path, self._line + 1, f"not UTF-8 text ({exc.reason})") from None
        self._first = False
        self._line += 1
        if "\r" in s.removesuffix("\r\n"):
            first, *self._pending = (p for p in self._LONE_CR.split(s) if p)
            return first
        return s


@contextlib.contextmanager
def _csv_errors(reader: Any, path: str | Path, line0: int) -> Iterator[None]:
    """csv errors of ``reader`` (which started after line ``line0``) as InputError."""
    try:
        yield
    except csv.Error as exc:
        raise _err(path, line0 + reader.line_num, f"malformed CSV ({exc})") from exc


def _header(reader: Any, path: str | Path, names: list[str]) -> _Columns:
    """Read and check the header, the first row of a ``csv.reader`` that is not blank."""
    header = None
    for row in reader:
        if any(c.strip() for c in row):
            header = [c.strip() for c in row]
            break
    if header is None:
        raise InputError(f"{path}: empty file: expected a header row "
                         f"({TIME_COLUMN},{','.join(names)})")
    hline = reader.line_num
    seen: dict[str, int] = {}
    for i, col in enumerate(header):
        if col in seen:
            raise _err(path, hline, f"duplicate column {col!r} (columns {seen[col] + 1} and "
                                    f"{i + 1})")
        seen[col] = i
    unknown = [c for c in header if c != TIME_COLUMN and c not in names]
    if unknown:
        raise _err(path, hline, f"unknown column {unknown[0]!r}: expected {TIME_COLUMN!r} and "
                                f"the config's sensors ({', '.join(names)})")
    missing = [c for c in (TIME_COLUMN, *names) if c not in seen]
    if missing:
        raise _err(path, hline, f"missing column {missing[0]!r} (header has "
                                f"{', '.join(header)})")
    return _Columns(seen[TIME_COLUMN], tuple(seen[n] for n in names), len(header))


def _rows(reader: Any, path: str | Path, names: list[str], cols: _Columns, line0: int,
          t_prev: float) -> Iterator[tuple[int, float, NDArray[np.float64]]]:
    """The data rows of a ``csv.reader`` (whose ``line_num`` is the physical line just read,
    counted from line ``line0``), after a row at time ``t_prev``."""
    ti, ncol = cols.time, cols.count
    for row in reader:
        line = line0 + reader.line_num
        if not any(c.strip() for c in row):
            continue                       # blank line: no data
        if len(row) != ncol:
            raise _err(path, line, f"expected {ncol} cells, got {len(row)}")
        t = _number(row[ti], path, line, TIME_COLUMN, allow_empty=False)
        if t < t_prev:
            raise _err(path, line, f"time goes backwards: t = {t!r} s after {t_prev!r} s")
        t_prev = t
        y = np.array([_number(row[c], path, line, n, allow_empty=True)
                      for c, n in zip(cols.sensors, names, strict=True)])
        yield line, t, y


def _number(cell: str, path: str | Path, line: int, col: str, *, allow_empty: bool) -> float:
    s = cell.strip()
    if not s:
        if allow_empty:
            return math.nan
        raise _err(path, line, f"column {col!r}: empty cell (the time is required)")
    try:
        v = float(s)
    except ValueError:
        raise _err(path, line, f"column {col!r}: not a number: {cell!r}") from None
    if not math.isfinite(v):
        hint = "; leave the cell empty for 'no sample'" if allow_empty else ""
        raise _err(path, line, f"column {col!r}: not a finite number: {cell!r}{hint}")
    return v


# -- bulk reading -------------------------------------------------------------------------------

class _NotPlainError(Exception):
    """The bulk parser cannot vouch for a block; the row reader takes over from its first line."""


def iter_signal_blocks(path: str | Path, sensor_names: Sequence[str],
                       block_bytes: int | None = None) -> Iterator[SignalBlock]:
    """The data rows of a signals CSV in blocks of about ``block_bytes`` (default
    :data:`BLOCK_BYTES`) of text: the rows, values and errors of :func:`iter_signals` (see the
    module docstring), at numpy's speed for plain files.

    :raises InputError: as :func:`iter_signals`, for the same line.
    """
    names = _check_names(sensor_names)
    block_bytes = BLOCK_BYTES if block_bytes is None else block_bytes
    with _open(path) as fh:
        raw = iter(fh.readline, b"")
        lines = _Lines(raw, path, 0)
        reader = csv.reader(lines)
        with _csv_errors(reader, path, 0):
            cols = _header(reader, path, names)
        line = reader.line_num                               # the header's line
        t_prev = -math.inf
        if lines.pending:                                    # a lone CR ended the header
            with _csv_errors(reader, path, 0):
                yield from _blocks_of_rows(_rows(reader, path, names, cols, 0, t_prev), fh)
            return
        while chunk := fh.readlines(block_bytes):
            try:
                t, y = _parse_block(b"".join(chunk), cols, len(names), t_prev)
            except _NotPlainError:
                reader = csv.reader(_Lines(itertools.chain(chunk, raw), path, line))
                with _csv_errors(reader, path, line):
                    yield from _blocks_of_rows(_rows(reader, path, names, cols, line, t_prev), fh)
                return
            line += len(chunk)
            if len(t):
                t_prev = float(t[-1])
                yield SignalBlock(t, y, fh.tell())


def _parse_block(data: bytes, cols: _Columns, m: int, t_prev: float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(t, y)`` of the complete lines ``data`` after a row at ``t_prev``; _NotPlainError where the
    row reader has to decide (an error, or text only it reads)."""
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n")
        if b"\r" in data:
            raise _NotPlainError
    if _NOT_PLAIN.search(data):
        raise _NotPlainError
    text = data.decode("ascii")
    # Empty cells become "nan": a cell cannot hold "nan" itself, _NOT_PLAIN has no letter 'n'.
    if ",," in text or ", " in text or ",\t" in text or ",\n" in text or text.endswith(","):
        text = _EMPTY_AFTER_COMMA.sub(",nan", text)
    if text[:1] in (",", " ", "\t") or "\n," in text or "\n " in text or "\n\t" in text:
        text = _BLANK_LINE.sub("", _EMPTY_FIRST.sub("nan,", text))
    if not text.strip("\n"):
        return np.empty(0), np.empty((0, m))
    try:
        a = np.loadtxt(io.StringIO(text), delimiter=",", comments=None, dtype=np.float64,
                       ndmin=2, quotechar=None)
    except ValueError:
        raise _NotPlainError from None
    if a.shape[1] != cols.count or np.isinf(a).any():
        raise _NotPlainError
    nan = np.isnan(a)
    blank = nan.all(axis=1)                # every cell empty: a blank row, no data
    if blank.any():
        a, nan = a[~blank], nan[~blank]
    t = a[:, cols.time]
    if nan[:, cols.time].any() or (len(t) and (t[0] < t_prev or (np.diff(t) < 0.0).any())):
        raise _NotPlainError
    return np.ascontiguousarray(t), np.ascontiguousarray(a[:, list(cols.sensors)])


def _blocks_of_rows(rows: Iterable[tuple[int, float, NDArray[np.float64]]], fh: BinaryIO,
                    per_block: int = 8192) -> Iterator[SignalBlock]:
    """Rows of the row reader gathered into blocks (``fh``: the file, for ``bytes_read``)."""
    ts: list[float] = []
    ys: list[NDArray[np.float64]] = []
    for _line, t, y in rows:
        ts.append(t)
        ys.append(y)
        if len(ts) == per_block:
            yield SignalBlock(np.array(ts), np.array(ys), fh.tell())
            ts, ys = [], []
    if ts:
        yield SignalBlock(np.array(ts), np.array(ys), fh.tell())


# -- writing ------------------------------------------------------------------------------------

class EstimateWriter:
    """Context manager writing the estimates CSV atomically (temp file, then rename).

    On leaving the ``with`` block normally the file is renamed over ``path``; on an exception
    the temporary file is removed and ``path`` is left as it was. With ``child=True`` the rows
    of :meth:`write_rows` are formatted in a second process
    (:class:`~psn_daemon.offline.rows_writer.ChildRowWriter`), in this one when it cannot start.
    """

    def __init__(self, path: str | Path, *, child: bool = False) -> None:
        self.path = Path(path)
        self._fh: TextIO | None = None
        self._tmp: str | None = None
        self._want_child = child
        self._child: ChildRowWriter | None = None
        self.rows = 0

    def __enter__(self) -> EstimateWriter:
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp",
                                         dir=self.path.parent if str(self.path.parent) else ".")
        self._fh = os.fdopen(fd, "w", newline="", encoding="utf-8")
        self._w = csv.writer(self._fh, lineterminator="\n")
        self._w.writerow(ESTIMATE_COLUMNS)
        if self._want_child:
            self._fh.flush()                   # the child appends after the header
            try:
                self._child = ChildRowWriter(self._tmp, len(ESTIMATE_COLUMNS),
                                             ESTIMATE_INT_COLUMNS)
            except OSError as exc:
                log.info("formatting the estimates in this process: %s", exc)
        return self

    def write(self, t: float, x: Sequence[float], p_diag: Sequence[float], nis: float,
              n_used: int, track: int, track_age_s: float,
              recognition: Sequence[float] = (0, math.nan, math.nan, math.nan)) -> None:
        """One row: time (s), state (mm, mm/s, lambda), the variances, NIS, n_used, the track
        state (a :class:`~psn_daemon.messages.TrackState` or its number), its age (s) and
        ``(object_class, object_p, size, size_sigma)`` (default: UNKNOWN, NaN)."""
        if self._child is not None:
            raise RuntimeError("write() with child=True: use write_rows()")
        self._w.writerow([repr(float(t)), *(repr(float(v)) for v in x),
                          *(repr(float(v)) for v in p_diag), repr(float(nis)), int(n_used),
                          int(track), repr(float(track_age_s)), int(recognition[0]),
                          *(repr(float(v)) for v in recognition[1:])])
        self.rows += 1

    def write_rows(self, flat: Sequence[float]) -> None:
        """Many rows at once, the same text as :meth:`write` row by row: ``flat`` holds each
        row's 19 numbers in :data:`ESTIMATE_COLUMNS` order, row after row, as Python floats
        (``n_used``, ``track`` and ``object_class`` may be ints or integral floats)."""
        ncol = len(ESTIMATE_COLUMNS)
        if self._child is not None:
            self._child.put(flat)
        else:
            assert self._fh is not None
            self._fh.write(format_rows(flat, ncol, ESTIMATE_INT_COLUMNS))
        self.rows += len(flat) // ncol

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        assert self._fh is not None and self._tmp is not None
        try:
            self._fh.close()
            if self._child is not None:
                if exc_type is None:
                    self._child.close()
                else:
                    self._child.abort()
            if exc_type is None:
                os.replace(self._tmp, self.path)
                self._tmp = None
        finally:
            if self._tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(self._tmp)
