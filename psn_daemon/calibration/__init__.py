"""Sensor calibration (paper Sec. 2.2): sweep input, the per-sensor fit of eq. (1) through
eq. (2), the Fig. 2 error projections and the ``psn-calibration/1`` file the config merges.

- :mod:`.sweep`: the sweep (cylinder centre per sensor frame and signal), its CSV reader/writer.
- :mod:`.fit`: eq. (2) transform, point screening, the least-squares fit, residual statistics.
- :mod:`.calfile`: writing the calibration file atomically.
- :mod:`.plots`: Fig. 2 as PNG (matplotlib) and as a rerun recording.
- :mod:`.capture`: a sweep captured through the daemon's board link (simulated positioner).
"""
