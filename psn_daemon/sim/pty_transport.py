"""The simulated board's serial port: a pseudo-terminal, optionally behind a stable symlink.

The host opens the pty's slave side (``/dev/pts/N``) with pyserial exactly as it opens
``/dev/ttyACM0``; the simulator reads and writes the master side. The master is non-blocking
and the simulator polls it with :func:`select.select`, so a full pty buffer (a host that does
not read) blocks nothing: :meth:`PtyTransport.write` returns how much the kernel took.

The simulator keeps its own descriptor of the slave open, so the pty survives the host closing
and reopening the port (a daemon restart), and the master never sees EIO between clients. The
slave is put in raw mode at once: without it the line discipline would echo the host's commands
back to the board and translate bytes (CR/LF, ^C).

A disconnect (:meth:`PtyTransport.close`) closes both descriptors: the host's next read fails
with ``SerialException``, as on a USB unplug, and the ``/dev/pts/N`` node vanishes once the host
closes its side. A re-plug (:meth:`PtyTransport.open` again) gets a new ``/dev/pts/M``; a
*link* path (``--link /tmp/psn-sim``) is re-pointed at each new pty with an atomic rename, so a
daemon configured with the link finds the board again. The link is removed while unplugged, as
``/dev/ttyACM0`` disappears on unplug.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import tty
from pathlib import Path

log = logging.getLogger(__name__)


class PtyTransport:
    """One pseudo-terminal at a time, re-openable, with an optional stable symlink.

    :param link: path of a symlink to maintain pointing at the current pty, or None.
    """

    def __init__(self, link: str | Path | None = None) -> None:
        self.link = Path(link) if link is not None else None
        self._master: int | None = None
        self._slave: int | None = None
        self.path: str | None = None
        self.opens = 0

    # -- lifecycle --------------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._master is not None

    @property
    def port(self) -> str:
        """What the host should open: the link if there is one, else the current pty path."""
        if self.link is not None:
            return str(self.link)
        if self.path is None:
            raise RuntimeError("the pty has not been opened yet")
        return self.path

    def open(self) -> str:
        """Create a new pty (raw, master non-blocking), re-point the link; return the slave path."""
        if self.is_open:
            self.close()
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        self.opens += 1
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)
        log.info("pty %s open%s", self.path, f" (link {self.link})" if self.link else "")
        return self.path

    def close(self) -> None:
        """Close both sides (the host sees an unplug); remove the link. Idempotent."""
        if self.link is not None and self.path is not None:
            with contextlib.suppress(OSError):
                if os.readlink(self.link) == self.path:
                    self.link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        if self._master is not None:
            log.info("pty %s closed", self.path)
        self._master = self._slave = None

    # -- I/O --------------------------------------------------------------------------------------

    def fileno(self) -> int:
        if self._master is None:
            raise OSError(errno.EBADF, "pty closed")
        return self._master

    def read(self, n: int = 65536) -> bytes:
        """What the host wrote, up to ``n`` bytes; ``b""`` when nothing is waiting."""
        if self._master is None:
            return b""
        try:
            return os.read(self._master, n)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:   # no slave open (cannot happen while we hold one)
                return b""
            raise

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Write what the pty buffer takes now; returns the number of bytes written (0 if full)."""
        if self._master is None or not data:
            return 0
        try:
            return os.write(self._master, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            if exc.errno == errno.EIO:
                return 0
            raise

    def wait(self, timeout_s: float, *, want_write: bool) -> tuple[bool, bool]:
        """Block up to ``timeout_s`` (s) until the host wrote something or (with ``want_write``)
        the pty can take more; returns ``(readable, writable)``."""
        if self._master is None:
            return False, False
        fd = self._master
        r, w, _ = select.select([fd], [fd] if want_write else [], [], max(0.0, timeout_s))
        return bool(r), bool(w)
