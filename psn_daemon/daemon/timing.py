"""Processing-time statistics of the real-time loop: a fixed ring of the last N frame times.

``add`` is one store and one increment per frame (no allocation); percentiles are computed only
when asked (status query, ~2 Hz status line).
"""

from __future__ import annotations

import math

import numpy as np

#: frames kept: a few seconds at 1 kHz
RING_SIZE = 4096


class LatencyRing:
    """The last :data:`RING_SIZE` processing times, ns in, µs out."""

    def __init__(self, size: int = RING_SIZE) -> None:
        self._buf = np.zeros(size, dtype=np.int64)
        self._size = size
        self._n = 0
        self._peak = 0

    def add(self, dt_ns: int) -> None:
        """Record one frame's processing time, ns."""
        self._buf[self._n % self._size] = dt_ns
        self._n += 1
        if dt_ns > self._peak:
            self._peak = dt_ns

    def take_peak_us(self) -> float:
        """The longest time added since the last call, µs (NaN if none was), and start anew: a
        reader at intervals (the step detail's ``loop_us``) never misses a spike in between."""
        p, self._peak = self._peak, 0
        return p * 1e-3 if p else math.nan

    @property
    def count(self) -> int:
        """Frames recorded since start (not capped by the ring)."""
        return self._n

    def percentiles_us(self, qs: tuple[float, ...] = (50.0, 99.0)) -> tuple[float, ...]:
        """Percentiles (0..100) over the frames in the ring, µs; NaN when empty."""
        n = min(self._n, self._size)
        if n == 0:
            return tuple(math.nan for _ in qs)
        vals = np.percentile(self._buf[:n], qs) * 1e-3
        return tuple(float(v) for v in vals)

    def max_us(self) -> float:
        n = min(self._n, self._size)
        return float(self._buf[:n].max()) * 1e-3 if n else math.nan
