"""pyserial backend of :class:`~psn_daemon.link.base.Link`: real ports, ptys and ``loop://``.

Ports open through :func:`serial.serial_for_url` with ``exclusive=True`` (an advisory
``flock`` on POSIX devices; URL handlers such as ``loop://`` accept and ignore it), so a second
daemon on the same port fails to open instead of stealing half the bytes.
"""

from __future__ import annotations

import logging
import os
import select

import serial

from psn_daemon.errors import LinkIOError, LinkOpenError, LinkTimeoutError
from psn_daemon.link.base import Link

log = logging.getLogger(__name__)

#: how long a write may block before it is a :class:`LinkTimeoutError`, s
WRITE_TIMEOUT_S = 1.0
#: most bytes taken per read (a USB burst is a few KiB)
READ_MAX = 65536


class SerialLink(Link):
    """A link on a pyserial port.

    :param url: device path or pyserial URL (``loop://``, ``/dev/pts/3``, ``/dev/ttyACM0``).
    :param baudrate: bit/s; ignored by USB CDC-ACM devices and ptys, kept for real UARTs.
    :raises LinkOpenError: if the port cannot be opened (absent, busy, no permission).
    """

    def __init__(self, url: str, baudrate: int = 921_600) -> None:
        super().__init__(url)
        self._timeout_s: float | None = None
        try:
            self._ser = serial.serial_for_url(url, baudrate=baudrate, timeout=0.0,
                                              write_timeout=WRITE_TIMEOUT_S, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._closed = True
            raise LinkOpenError(f"cannot open {url}: {exc}") from exc
        # POSIX ports (devices, ptys) are read with one select + one read of everything
        # available; pyserial's read(n) would loop select/read per call. URL handlers such as
        # loop:// have no descriptor and go through pyserial.
        try:
            self._fd: int | None = self._ser.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException, OSError):
            self._fd = None

    def _set_timeout(self, timeout_s: float) -> None:
        # Setting pyserial's timeout reconfigures the port (tcsetattr), so only when it changes.
        if timeout_s != self._timeout_s:
            self._ser.timeout = timeout_s
            self._timeout_s = timeout_s

    def _read(self, timeout_s: float) -> bytes:
        fd = self._fd
        if fd is not None:
            try:
                r, _, _ = select.select((fd,), (), (), max(0.0, timeout_s))
                if not r:
                    return b""
                data = os.read(fd, READ_MAX)
            except OSError as exc:  # EIO after a hang-up (USB unplug, pty closed)
                raise LinkIOError(f"{self.url}: read failed: {exc}") from exc
            if not data:
                raise LinkIOError(f"{self.url}: read failed: device disconnected (end of file)")
            return data
        try:
            n = self._ser.in_waiting
            if n:
                return self._ser.read(n)
            self._set_timeout(max(0.0, timeout_s))
            first = self._ser.read(1)
            if not first:
                return b""
            n = self._ser.in_waiting
            return first + self._ser.read(n) if n else first
        except (serial.SerialException, OSError) as exc:
            raise LinkIOError(f"{self.url}: read failed: {exc}") from exc

    def _write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
        except serial.SerialTimeoutException as exc:
            raise LinkTimeoutError(f"{self.url}: write timed out after {WRITE_TIMEOUT_S} s") from exc
        except (serial.SerialException, OSError) as exc:
            raise LinkIOError(f"{self.url}: write failed: {exc}") from exc

    def _close(self) -> None:
        self._ser.close()


def open_link(url: str, baudrate: int = 921_600) -> SerialLink:
    """Open ``url`` (see :class:`SerialLink`).

    :raises LinkOpenError: if it cannot be opened.
    """
    return SerialLink(url, baudrate)
