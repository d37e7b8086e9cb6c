"""pyserial backend of :class:`~psn_daemon.link.base.Link`: real ports, ptys and ``loop://``.

Ports open through :func:`serial.serial_for_url` with ``exclusive=True`` (an advisory
``flock`` on POSIX devices; URL handlers such as ``loop://`` accept and ignore it), so a second
daemon on the same port fails to open instead of stealing half the bytes.

When an open fails, the reason decides what the caller does with it:

- the path does not exist (a USB board unplugged): :class:`LinkOpenError`, retried;
- the path exists but is not a terminal (a regular file, a directory, ``/dev/null``):
  :class:`PortNotSerialError`, a configuration error that retrying cannot fix;
- another process holds the port's lock: :class:`PortBusyError`, naming the holder from
  ``/proc/locks`` (or, failing that, from the processes' open descriptors in ``/proc``).
"""

from __future__ import annotations

import errno
import logging
import os
import select
import stat

import serial

from psn_daemon.errors import (
    LinkIOError,
    LinkOpenError,
    LinkTimeoutError,
    PortBusyError,
    PortNotSerialError,
)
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
    :raises LinkOpenError: if the port cannot be opened (absent, no permission);
        :class:`PortBusyError` (a subclass) if another process holds it.
    :raises PortNotSerialError: the path exists but is not a serial device or pty.
    """

    def __init__(self, url: str, baudrate: int = 921_600) -> None:
        super().__init__(url)
        self._timeout_s: float | None = None
        try:
            self._ser = serial.serial_for_url(url, baudrate=baudrate, timeout=0.0,
                                              write_timeout=WRITE_TIMEOUT_S, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._closed = True
            diagnose_open_failure(url, exc)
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


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISREG, "regular file"), (stat.S_ISDIR, "directory"),
                       (stat.S_ISFIFO, "FIFO"), (stat.S_ISSOCK, "socket"),
                       (stat.S_ISBLK, "block device")):
        if test(mode):
            return name
    return "file"


def diagnose_open_failure(url: str, exc: BaseException) -> None:
    """Raise the specific error of a failed open of ``url``, if there is one (see the module
    docstring); return if the failure may pass (absent path, no permission, a URL handler).

    :raises PortNotSerialError: the path exists and is not a terminal.
    :raises PortBusyError: another process holds the port's lock.
    """
    if "://" in url:
        return
    try:
        st = os.stat(url)
    except OSError:
        return  # absent (unplugged) or not ours to look at: the caller retries
    if not stat.S_ISCHR(st.st_mode):
        raise PortNotSerialError(f"{url} is a {_kind(st.st_mode)}, not a serial device or pty: "
                                 "give the board's device (e.g. /dev/ttyACM0) as --port or "
                                 "board.port") from exc
    try:
        fd = os.open(url, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        fd = -1  # no permission, or busy at open (EBUSY): decided below
    if fd >= 0:
        try:
            tty = os.isatty(fd)
        finally:
            os.close(fd)
        if not tty:
            raise PortNotSerialError(f"{url} is a character device but not a terminal (not a "
                                     "serial port or pty): give the board's device as --port or "
                                     "board.port") from exc
    code = getattr(exc, "errno", None)
    if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY) or "exclusively lock" in str(exc):
        holder = port_holder(url)
        who = holder if holder is not None else (
            f"another process (not visible from here; `fuser -v {url}` may name it)")
        raise PortBusyError(f"{url} is in use by {who}", holder) from exc


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            args = f.read().split(b"\0")
    except OSError:
        return ""
    return " ".join(" ".join(a.decode("utf-8", "replace").split()) for a in args if a)[:200]


def _describe(pid: int) -> str:
    cmd = _cmdline(pid)
    me = " (this process)" if pid == os.getpid() else ""
    return f"pid {pid}{me}" + (f" ({cmd})" if cmd else "")


def port_holder(path: str) -> str | None:
    """Who holds ``path``: ``"pid N (command line)"`` of the process with a lock on it in
    ``/proc/locks``, else of the first other process with it open, else None (not Linux, or the
    holder is another user's and hidden)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    key = (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
    try:
        with open("/proc/locks") as f:
            lines = f.read().splitlines()
    except OSError:
        lines = []
    for line in lines:
        parts = line.split()
        # "1: FLOCK  ADVISORY  WRITE 12345 00:1b:4 0 EOF" (a blocked waiter has "->" first)
        if len(parts) < 6 or parts[1] == "->":
            continue
        try:
            maj, mnr, ino = parts[5].split(":")
            pid = int(parts[4])
            if (int(maj, 16), int(mnr, 16), int(ino)) == key and pid > 0:
                return _describe(pid)
        except ValueError:
            continue
    real = os.path.realpath(path)
    try:
        pids = sorted(int(d) for d in os.listdir("/proc") if d.isdigit())
    except OSError:
        return None
    for pid in pids:
        if pid == os.getpid():
            continue
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") == real:
                    return _describe(pid)
            except OSError:
                continue
    return None


def open_link(url: str, baudrate: int = 921_600) -> SerialLink:
    """Open ``url`` (see :class:`SerialLink`).

    :raises LinkOpenError: if it cannot be opened (:class:`PortBusyError` when held).
    :raises PortNotSerialError: the path is not a serial device or pty.
    """
    return SerialLink(url, baudrate)
