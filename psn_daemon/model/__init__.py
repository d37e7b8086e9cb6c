"""Numerical model of the PSN: the sensor model (eq. 1), the geometry (eq. 2) and their
combination into the EKF's measurement function h(x) and Jacobian H, for each object model
(:mod:`psn_daemon.model.objects`: the paper's cylinder, a cylinder of estimated radius, a flat
surface, a corner). No I/O here."""

from psn_daemon.model.geometry import sensor_frame, theta_d
from psn_daemon.model.measurement import SensorArray, measure
from psn_daemon.model.objects import (
    MODEL_KINDS,
    Corner,
    Cylinder,
    CylinderRadius,
    ObjectModel,
    Plane,
    object_model,
)
from psn_daemon.model.sensor import sensor_response, sensor_response_partials

__all__ = [
    "MODEL_KINDS",
    "Corner",
    "Cylinder",
    "CylinderRadius",
    "ObjectModel",
    "Plane",
    "SensorArray",
    "measure",
    "object_model",
    "sensor_frame",
    "sensor_response",
    "sensor_response_partials",
    "theta_d",
]
