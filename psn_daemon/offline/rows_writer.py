"""Rows of numbers formatted as CSV text in a second process, while the first computes them.

Formatting a float as its ``repr`` costs about half of what a filter step does, so on a
machine with two or more cores ``psn-daemon estimate`` hands the formatting of its estimates
to a child process: :class:`ChildRowWriter` (in the parent) sends each block of rows as raw
float64 values through a pipe, and this file, run as a script (``python -I -S rows_writer.py
PATH NCOL``, standard library only, so the child starts in milliseconds), formats them with
the same ``%``-format the parent would use and appends them to ``PATH``.

Every column is a float written with ``%r`` but the integer counts, written with ``%d``: the
last column by default, or those listed (0-based) in ``INTS`` (``python -I -S rows_writer.py
PATH NCOL INTS``, comma-separated).

Protocol on the child's stdin: blocks of ``<q count>`` (native 8-byte int: the number of
values) followed by ``count`` native float64 values, row after row, ``NCOL`` per row; a count
of 0 ends the stream. The child exits 0 once all is written; on a write error it prints
``strerror`` to stderr and exits 1; a stream that ends without the final 0 exits 1 silently.
"""

from __future__ import annotations

import queue
import struct
import subprocess
import sys
import threading
from array import array
from collections.abc import Sequence
from typing import BinaryIO

_COUNT = struct.Struct("=q")


def row_format(ncol: int, ints: Sequence[int] | None = None) -> str:
    """``%``-format of one row of ``ncol`` numbers: ``repr`` of each but the integer counts at
    the 0-based columns ``ints`` (default: the last): what ``csv.writer`` makes of those cells,
    with a LF."""
    int_cols = {ncol - 1} if ints is None else set(ints)
    return ",".join("%d" if i in int_cols else "%r" for i in range(ncol)) + "\n"


def format_rows(flat: Sequence[float], ncol: int, ints: Sequence[int] | None = None) -> str:
    """The CSV text of the rows in ``flat`` (``ncol`` values per row, row after row; the
    columns ``ints`` are integers, as :func:`row_format`)."""
    n, rest = divmod(len(flat), ncol)
    if rest:
        raise ValueError(f"{len(flat)} values are not rows of {ncol}")
    return (row_format(ncol, ints) * n) % tuple(flat)


class ChildRowWriter:
    """The parent's end: starts the child on ``path`` (which it appends to) and feeds it.

    :meth:`put` queues a block and returns at once (a pump thread writes it to the pipe, so
    the caller computes the next block meanwhile; at most two blocks wait). :meth:`close`
    waits until all is written and raises OSError with the child's message if it failed;
    :meth:`abort` stops the child without waiting for its work.

    :raises OSError: when the child cannot be started.
    """

    def __init__(self, path: str, ncol: int, ints: Sequence[int] | None = None) -> None:
        self.ncol = ncol
        argv = [sys.executable, "-I", "-S", __file__, path, str(ncol)]
        if ints is not None:
            argv.append(",".join(str(int(i)) for i in ints))
        self._proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        self._queue: queue.Queue[array[float] | None] = queue.Queue(maxsize=2)
        self._broken = False
        self._err = b""
        self._pump = threading.Thread(target=self._run, name="rows-writer", daemon=True)
        self._pump.start()

    def put(self, flat: Sequence[float]) -> None:
        """Queue rows (``ncol`` values each, row after row) to be formatted and appended.

        :raises OSError: as :meth:`close`, once the child has failed.
        """
        if len(flat) % self.ncol:
            raise ValueError(f"{len(flat)} values are not rows of {self.ncol}")
        if self._broken:
            self.close()                  # raises with the child's message
        if flat:
            self._queue.put(array("d", flat))

    def _run(self) -> None:
        stdin = self._proc.stdin
        assert stdin is not None
        while (block := self._queue.get()) is not None:
            if self._broken:
                continue                  # keep draining, so put() never blocks for good
            try:
                stdin.write(_COUNT.pack(len(block)))
                stdin.write(memoryview(block).cast("B"))
            except OSError:               # the child died (its message comes with close())
                self._broken = True
        if not self._broken:
            try:
                stdin.write(_COUNT.pack(0))
                stdin.flush()
            except OSError:
                self._broken = True

    def close(self) -> None:
        """Wait until the child has written every row.

        :raises OSError: with the child's message when it could not write them.
        """
        self._finish()
        if self._proc.returncode != 0:
            msg = self._err.decode("utf-8", "replace").strip() or \
                f"exit status {self._proc.returncode}"
            raise OSError(f"the CSV writer process failed: {msg}")

    def abort(self) -> None:
        """Stop the child now (its output is to be discarded)."""
        self._proc.kill()
        self._finish()

    def _finish(self) -> None:
        if self._pump.is_alive():
            self._queue.put(None)
            self._pump.join()
        if self._proc.returncode is None:
            self._err = self._proc.communicate()[1]


def _read_exact(f: BinaryIO, n: int) -> bytes | None:
    data = f.read(n)
    return data if len(data) == n else None


def main(argv: Sequence[str]) -> int:
    """The child: format the blocks on stdin into ``argv[0]`` (appended), ``argv[1]`` columns,
    the integer ones listed in ``argv[2]`` (default: the last)."""
    path, ncol = argv[0], int(argv[1])
    ints = [int(v) for v in argv[2].split(",") if v] if len(argv) > 2 else None
    src = sys.stdin.buffer
    try:
        with open(path, "a", encoding="utf-8", newline="") as out:
            while (head := _read_exact(src, _COUNT.size)) is not None:
                (count,) = _COUNT.unpack(head)
                if count == 0:
                    return 0
                data = _read_exact(src, 8 * count)
                if data is None:
                    return 1
                block = array("d")
                block.frombytes(data)
                out.write(format_rows(block.tolist(), ncol, ints))
    except OSError as exc:
        print(exc.strerror or exc, file=sys.stderr)
        return 1
    return 1                              # the stream ended without its final 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
