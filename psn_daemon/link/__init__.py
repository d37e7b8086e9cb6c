"""The byte pipe to the board: :class:`Link` and its pyserial backend (:class:`SerialLink`).

A link moves bytes only; framing lives in :mod:`firmware_protocol`, maths in the estimation
layer. ``open_link(url)`` accepts anything :func:`serial.serial_for_url` does: a device path
(``/dev/ttyACM0``), the simulated board's pty, or ``loop://`` for tests.
"""

from psn_daemon.link.base import Link
from psn_daemon.link.serial_link import SerialLink, open_link

__all__ = ["Link", "SerialLink", "open_link"]
