"""Estimation: the paper's EKF (eqs. (3) to (5)) and its process-noise models. No I/O.

- :class:`~psn_daemon.estimation.ekf.Ekf`: the reference implementation (numpy, batch).
- :class:`~psn_daemon.estimation.fast_ekf.FastEkf`: the same filter, fast (what the daemon runs).
- :func:`~psn_daemon.estimation.fast_ekf.make_ekf`: pick one; both follow
  :class:`~psn_daemon.estimation.ekf.EkfLike`.
"""

from psn_daemon.estimation.ekf import Ekf, EkfLike, StepResult
from psn_daemon.estimation.fast_ekf import FastEkf, StepOut, make_ekf

__all__ = ["Ekf", "EkfLike", "FastEkf", "StepOut", "StepResult", "make_ekf"]
