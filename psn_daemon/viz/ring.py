"""A single-producer, single-consumer byte ring in shared memory: how the 1 kHz loop hands its
rerun records to the logger process without a system call.

One side writes (:meth:`ShmRing.put`: a ``memcpy`` and an 8-byte store), the other reads
whenever it likes (:meth:`ShmRing.take`). A pipe write of the same records would be a system
call in the loop, slower and with a longer tail. The memory is a ``memfd`` the child process
maps from an inherited fd.

Layout: a 64-byte header, ``head`` (bytes ever written, u64, at 0; written by the producer
only) and ``tail`` (bytes ever consumed, u64, at 8; written by the consumer only), then the
data area of ``capacity`` bytes, used modulo its size. ``put`` is all or nothing: it returns
False when there is no room (the caller keeps the record and tries again later).

Memory ordering: Python has no fences. On x86 stores are seen in order, so data written before
``head`` is there when ``head`` is. To be safe on weakly ordered CPUs (ARM boards) too, the
consumer takes only the bytes below the ``head`` it saw on its *previous* call (made
:data:`psn_daemon.viz.logger_proc.READ_PAUSE_S` earlier, so long visible), and publishes as
``tail`` only what its earlier calls had finished reading; :meth:`take_all` (at the end,
after the producer closed its pipe: a system call on both sides) takes everything.
"""

from __future__ import annotations

import mmap
import os
import struct

_U64 = struct.Struct("<Q")
_get, _put = _U64.unpack_from, _U64.pack_into
HEADER = 64


class ShmRing:
    """One end of the ring on a shared-memory fd (see the module docstring).

    :param fd: a memfd of ``HEADER + capacity`` bytes (:meth:`create` makes one).
    :param capacity: bytes of the data area.
    """

    def __init__(self, fd: int, capacity: int) -> None:
        self.fd = fd
        self.capacity = capacity
        self._m = mmap.mmap(fd, HEADER + capacity)
        self._view = memoryview(self._m)
        self._data = self._view[HEADER:]
        # producer's copy of head (it alone writes it); consumer's state
        self._head = _get(self._m, 0)[0]
        self._read = _get(self._m, 8)[0]    # consumer: bytes taken so far
        self._visible = self._read          # consumer: the head seen on the previous call

    @classmethod
    def create(cls, capacity: int) -> ShmRing:
        """A new, zeroed ring (Linux ``memfd_create``; the fd is inheritable by a child).

        :raises OSError: where shared memory cannot be had.
        """
        fd = os.memfd_create("psn-rerun-ring", 0)
        os.ftruncate(fd, HEADER + capacity)
        os.set_inheritable(fd, True)
        return cls(fd, capacity)

    # -- producer ------------------------------------------------------------------------------

    def free(self) -> int:
        """Bytes that fit now."""
        tail = _U64.unpack_from(self._m, 8)[0]
        return self.capacity - (self._head - tail)

    def put(self, data: bytes | bytearray) -> bool:
        """Append ``data`` (whole records) whole, or nothing (False) when it does not fit."""
        n = len(data)
        head, cap = self._head, self.capacity
        if n > cap - (head - _get(self._m, 8)[0]):
            return False
        pos = head % cap
        end = pos + n
        if end <= cap:
            self._m[HEADER + pos:HEADER + end] = data
        else:                                   # wraps around the end
            first = cap - pos
            self._m[HEADER + pos:HEADER + cap] = data[:first]
            self._m[HEADER:HEADER + n - first] = data[first:]
        self._head = head + n
        _put(self._m, 0, head + n)              # after the data: what makes it visible
        return True

    # -- consumer ------------------------------------------------------------------------------

    def take(self) -> bytes:
        """The bytes written up to the head seen on the previous call (see the module
        docstring); marks those taken by earlier calls as free."""
        _put(self._m, 8, self._read)
        end = self._visible
        self._visible = _get(self._m, 0)[0]
        return self._copy(end)

    def take_all(self) -> bytes:
        """Everything written so far (once the producer has stopped)."""
        out = self._copy(_get(self._m, 0)[0])
        self._visible = self._read
        _put(self._m, 8, self._read)
        return out

    def _copy(self, end: int) -> bytes:
        start, self._read = self._read, max(self._read, end)
        n = self._read - start
        if n <= 0:
            return b""
        pos = start % self.capacity
        first = min(n, self.capacity - pos)
        out = bytes(self._data[pos:pos + first])
        if first < n:
            out += bytes(self._data[:n - first])
        return out

    def close(self) -> None:
        """Unmap and close the fd (either end)."""
        self._data.release()
        self._view.release()
        self._m.close()
        os.close(self.fd)
