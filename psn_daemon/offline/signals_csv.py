"""CSV files of calibrated signals (input) and of estimates (output). I/O only, no maths.

Signals (read by ``psn-daemon estimate``), see docs/filter.md § Offline estimation::

    t,s1,s2,s3,s4            header: the time column t (s) and one column per sensor name
    0.000,101.2,98.7,,97.1   calibrated signal h of eq. (1), mV; an empty cell = no sample

Columns may come in any order; every sensor of the config must have exactly one column and no
other column is allowed. Every error is an :class:`~psn_daemon.errors.InputError` naming the
file and the line.

Estimates (written by ``psn-daemon estimate``, and by ``replay --output``)::

    t,q1,q1_dot,q2,q2_dot,lambda,var_q1,...,var_lambda,nis,n_used

Floats are written with ``repr`` (the shortest text that reads back to the same float).
:class:`EstimateWriter` writes to a temporary file next to the target and renames it over the
target only on success, so a failed run leaves no partial output.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import STATE_NAMES
from psn_daemon.errors import InputError

TIME_COLUMN = "t"

#: Header of the estimates CSV: board time (s), the state, the diagonal of P, NIS and n_used.
ESTIMATE_COLUMNS: tuple[str, ...] = (TIME_COLUMN, *STATE_NAMES,
                                     *(f"var_{n}" for n in STATE_NAMES), "nis", "n_used")


def _err(path: str | Path, line: int, msg: str) -> InputError:
    return InputError(f"{path}: line {line}: {msg}")


def iter_signals(path: str | Path, sensor_names: Sequence[str]
                 ) -> Iterator[tuple[int, float, NDArray[np.float64]]]:
    """Yield ``(line, t, y)`` per data row: the row's line number, its time (s) and the signals
    (mV) in the order of ``sensor_names``, NaN where the cell is empty.

    :raises InputError: when the file cannot be read or decoded, the header lacks a sensor or
        the time column, repeats a column or has an unknown one, a row has the wrong number of
        cells, a cell is not a finite number, or the time goes backwards.
    """
    names = list(sensor_names)
    if TIME_COLUMN in names:
        raise InputError(f"a sensor is named {TIME_COLUMN!r}, which is the time column's name")
    try:
        fh = open(path, newline="", encoding="utf-8-sig")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    with fh:
        reader = csv.reader(fh)
        try:
            yield from _rows(reader, path, names)
        except UnicodeDecodeError as exc:
            raise _err(path, reader.line_num + 1, f"not UTF-8 text ({exc.reason})") from exc
        except csv.Error as exc:
            raise _err(path, reader.line_num, f"malformed CSV ({exc})") from exc


def _rows(reader: Any, path: str | Path, names: list[str]
          ) -> Iterator[tuple[int, float, NDArray[np.float64]]]:
    """The rows of a ``csv.reader`` (whose ``line_num`` is the physical line just read)."""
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
    ti = seen[TIME_COLUMN]
    cols = [seen[n] for n in names]
    ncol = len(header)
    t_prev = -math.inf
    for row in reader:
        line = reader.line_num
        if not any(c.strip() for c in row):
            continue                       # blank line: no data
        if len(row) != ncol:
            raise _err(path, line, f"expected {ncol} cells, got {len(row)}")
        t = _number(row[ti], path, line, TIME_COLUMN, allow_empty=False)
        if t < t_prev:
            raise _err(path, line, f"time goes backwards: t = {t!r} s after {t_prev!r} s")
        t_prev = t
        y = np.array([_number(row[c], path, line, n, allow_empty=True)
                      for c, n in zip(cols, names, strict=True)])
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


class EstimateWriter:
    """Context manager writing the estimates CSV atomically (temp file, then rename).

    On leaving the ``with`` block normally the file is renamed over ``path``; on an exception
    the temporary file is removed and ``path`` is left as it was.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: TextIO | None = None
        self._tmp: str | None = None
        self.rows = 0

    def __enter__(self) -> EstimateWriter:
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp",
                                         dir=self.path.parent if str(self.path.parent) else ".")
        self._fh = os.fdopen(fd, "w", newline="", encoding="utf-8")
        self._w = csv.writer(self._fh, lineterminator="\n")
        self._w.writerow(ESTIMATE_COLUMNS)
        return self

    def write(self, t: float, x: Sequence[float], p_diag: Sequence[float], nis: float,
              n_used: int) -> None:
        """One row: time (s), state (mm, mm/s, lambda), the variances, NIS and n_used."""
        self._w.writerow([repr(float(t)), *(repr(float(v)) for v in x),
                          *(repr(float(v)) for v in p_diag), repr(float(nis)), int(n_used)])
        self.rows += 1

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        assert self._fh is not None and self._tmp is not None
        try:
            self._fh.close()
            if exc_type is None:
                os.replace(self._tmp, self.path)
                self._tmp = None
        finally:
            if self._tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(self._tmp)
