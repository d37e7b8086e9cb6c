"""Geometry of a cylinder seen by a sensor: the paper's ^Si T_G (Sec. 3), eq. (2) and Fig. 1.

The object centre ``(q1, q2)`` in the gripper frame G is transformed into sensor *i*'s frame,
giving a lateral offset ``u`` and a range ``w`` along the line of sight (the paper's q1 and q3
of Sec. 2.2; the paper's text swaps their sweep ranges, this is the consistent assignment).
Then, for a cylinder of radius ``r``,

    theta = asin(u / r),    d = w - r * cos(theta)                                         (2)

``theta`` is the angle between the line of sight and the surface normal at the point the line
of sight meets, and ``d`` the distance from the sensor's face to the surface along it. All
lengths are mm, angles rad. Eq. (2) needs ``|u| < r``; callers mask the rest.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def sensor_frame(
    q1: ArrayLike, q2: ArrayLike, sx: ArrayLike, sy: ArrayLike, cos_a: ArrayLike, sin_a: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Object centre in sensor frame: ``(u, w)`` in mm, by ^Si T_G of Sec. 3.

    ``(sx, sy)`` is the centre of the sensor face in G and ``(cos_a, sin_a)`` its line of sight.
    ``w`` is along the line of sight, ``u`` 90° counter-clockwise of it.
    """
    dx = np.asarray(q1, dtype=float) - sx
    dy = np.asarray(q2, dtype=float) - sy
    u = -np.asarray(sin_a) * dx + np.asarray(cos_a) * dy
    w = np.asarray(cos_a) * dx + np.asarray(sin_a) * dy
    return u, w


def sensor_transform(x: float, y: float, alpha: float) -> FloatArray:
    """The paper's ^Si T_G (Sec. 3) for a sensor face at ``(x, y)`` (mm, in G) looking along
    ``alpha`` (rad from G's x-axis): the 3×3 homogeneous matrix with
    ``[u, w, 1]^T = T @ [q1, q2, 1]^T``, the map :func:`sensor_frame` applies."""
    c, s = math.cos(alpha), math.sin(alpha)
    # Rows are the sensor axes expressed in G: u = (-sin a, cos a), w = (cos a, sin a).
    return np.array([[-s, c, s * x - c * y], [c, s, -c * x - s * y], [0.0, 0.0, 1.0]])


def theta_d(u: ArrayLike, w: ArrayLike, r: float) -> tuple[FloatArray, FloatArray]:
    """Eq. (2): angle (rad) and surface distance (mm) for a centre at ``(u, w)``; needs |u| < r."""
    u = np.asarray(u, dtype=float)
    theta = np.arcsin(u / r)
    return theta, np.asarray(w, dtype=float) - r * np.cos(theta)


def theta_d_partials(
    u: ArrayLike, w: ArrayLike, r: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Eq. (2) with its derivatives: ``theta, d, dtheta/du, dd/du`` (``dd/dw`` is 1, ``dtheta/dw`` 0)."""
    u = np.asarray(u, dtype=float)
    root = np.sqrt(r * r - u * u)      # = r cos(theta)
    theta = np.arcsin(u / r)
    d = np.asarray(w, dtype=float) - root
    return theta, d, 1.0 / root, u / root
