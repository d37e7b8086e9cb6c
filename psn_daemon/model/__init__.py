"""Numerical model of the PSN: the sensor model (eq. 1), the geometry (eq. 2) and their
combination into the EKF's measurement function h(x) and Jacobian H. No I/O here."""

from psn_daemon.model.geometry import sensor_frame, theta_d
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.model.sensor import sensor_response, sensor_response_partials

__all__ = [
    "SensorArray",
    "measure",
    "sensor_frame",
    "sensor_response",
    "sensor_response_partials",
    "theta_d",
]
