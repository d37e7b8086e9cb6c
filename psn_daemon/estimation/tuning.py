"""Process noise Q for a step of length tau (paper eq. (3): E[w_k w_l] = Q δ_kl).

The paper gives Q per filter step. Since the board's sample period varies (and frames drop),
psn builds Q from tau:

- ``cwna`` (default): continuous white-noise acceleration on each axis. For an axis with
  spectral density q (mm²/s³) the discretised block is ``q * [[tau³/3, tau²/2], [tau²/2, tau]]``;
  lambda gets a random walk ``lambda_psd * tau``.
- ``per_step``: the paper's diagonal Q, stated at ``step_rate_hz`` and scaled linearly,
  ``Q(tau) = Q_step * tau * step_rate_hz``, so at the stated rate it is exactly the paper's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.types import ProcessNoise


def process_noise(pn: ProcessNoise, tau: float) -> NDArray[np.float64]:
    """Q (5×5) for a step of ``tau`` seconds; units follow the state (mm, mm/s, lambda)."""
    Q = np.zeros((5, 5))
    if pn.model == "cwna":
        t2 = tau * tau
        block = np.array([[t2 * tau / 3.0, t2 / 2.0], [t2 / 2.0, tau]])
        Q[0:2, 0:2] = pn.accel_psd[0] * block
        Q[2:4, 2:4] = pn.accel_psd[1] * block
        Q[4, 4] = pn.lambda_psd * tau
    else:
        Q[np.diag_indices(5)] = np.asarray(pn.per_step) * (tau * pn.step_rate_hz)
    return Q


def transition(tau: float) -> NDArray[np.float64]:
    """Phi of eq. (3): constant velocity on each axis, constant lambda."""
    Phi = np.eye(5)
    Phi[0, 1] = tau
    Phi[2, 3] = tau
    return Phi
