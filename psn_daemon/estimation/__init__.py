"""Estimation: the paper's EKF (eqs. (3) to (5)) and its process-noise models. No I/O."""
