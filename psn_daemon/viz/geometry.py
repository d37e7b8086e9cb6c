"""Geometry of the gripper view, in the gripper frame G (mm). Pure numpy, no rerun, no I/O.

Shapes are returned as point arrays ready for line strips: a closed outline repeats its first
point at the end.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

from psn_daemon.model.measurement import SensorArray
from psn_daemon.model.objects import Plane

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


def circle_strip(centre: FloatArray, radius: float, n_pts: int = 64) -> FloatArray:
    """Closed outline of a circle: ``(n_pts + 1, 2)`` points in mm."""
    th = np.linspace(0.0, 2.0 * np.pi, n_pts + 1)
    return np.column_stack([centre[0] + radius * np.cos(th), centre[1] + radius * np.sin(th)])


def cov_ellipse_strip(mean: FloatArray, P2: FloatArray, n_sigma: float = 2.0,
                      n_pts: int = 64) -> FloatArray:
    """Closed outline of the ``n_sigma`` ellipse of a 2×2 covariance ``P2`` (mm²) about ``mean``.

    Every point ``p`` satisfies ``(p - mean)^T P2^{-1} (p - mean) = n_sigma²``; the ellipse is
    rotated along P2's eigenvectors (rerun's Ellipses2D is axis-aligned only, hence a strip).
    """
    P2 = 0.5 * (P2 + P2.T)
    w, V = np.linalg.eigh(P2)
    w = np.clip(w, 0.0, None)
    th = np.linspace(0.0, 2.0 * np.pi, n_pts + 1)
    unit = np.stack([np.cos(th), np.sin(th)])
    return (V @ (n_sigma * np.sqrt(w)[:, None] * unit)).T + mean


def cov_ellipse_matrix(P2: FloatArray, n_sigma: float = 2.0) -> FloatArray:
    """The 2×2 map ``L`` taking the unit circle onto the ``n_sigma`` ellipse of ``P2``:
    ``L Lᵀ = n_sigma² P2`` (``L = V diag(n_sigma √w)``, rotated along P2's eigenvectors)."""
    P2 = 0.5 * (P2 + P2.T)
    w, V = np.linalg.eigh(P2)
    return V * (n_sigma * np.sqrt(np.clip(w, 0.0, None)))[None, :]


def los_segments(arr: SensorArray, length: float) -> FloatArray:
    """Each sensor's line of sight from its face centre, ``(m, 2, 2)`` in mm."""
    start = np.column_stack([arr.sx, arr.sy])
    end = start + length * np.column_stack([arr.cos_a, arr.sin_a])
    return np.stack([start, end], axis=1)


def face_segments(arr: SensorArray, width: float = 8.0) -> FloatArray:
    """A short bar across each sensor's face (perpendicular to its line of sight), ``(m, 2, 2)``."""
    c = np.column_stack([arr.sx, arr.sy])
    u = np.column_stack([-arr.sin_a, arr.cos_a]) * (0.5 * width)
    return np.stack([c - u, c + u], axis=1)


def palm_outline(arr: SensorArray, margin: float = 15.0, depth: float = 10.0) -> FloatArray:
    """A rectangle behind the sensors standing in for the palm, closed strip in mm.

    It spans the sensors' x-extent plus ``margin`` and sits ``depth`` behind the lowest face.
    """
    x0, x1 = float(arr.sx.min()) - margin, float(arr.sx.max()) + margin
    y1 = float(arr.sy.min())
    y0 = y1 - depth
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])


def los_hits(arr: SensorArray, centre: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Where each line of sight first meets the circle of ``arr.radius`` about ``centre``.

    Returns ``(points (m, 2) mm, hit mask (m,))``; the model's domain is the same |u| < r test
    as eq. (2). Points where there is no hit are NaN.
    """
    dx = centre[0] - arr.sx
    dy = centre[1] - arr.sy
    u = -arr.sin_a * dx + arr.cos_a * dy           # lateral offset of the centre (eq. 2's u)
    w = arr.cos_a * dx + arr.sin_a * dy            # range of the centre along the line of sight
    r = arr.radius
    hit = (np.abs(u) < r) & (w > 0)
    t = w - np.sqrt(np.clip(r * r - u * u, 0.0, None))  # = d of eq. (2)
    pts = np.column_stack([arr.sx + t * arr.cos_a, arr.sy + t * arr.sin_a])
    pts[~hit] = np.nan
    return pts, hit


def view_bounds(arr: SensorArray, los_length: float, margin: float = 20.0
                ) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and y ranges (mm, in G) that show the palm and every line of sight in full."""
    seg = los_segments(arr, los_length).reshape(-1, 2)
    pts = np.vstack([seg, palm_outline(arr)])
    lo = pts.min(axis=0) - margin
    hi = pts.max(axis=0) + margin
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def trail_segments(points: FloatArray, max_alpha: int = 220) -> tuple[FloatArray, NDArray[np.uint8]]:
    """Segments between consecutive trail points, oldest first, with RGBA alpha fading in.

    ``points`` is ``(k, 2)``; returns ``(segments (k-1, 2, 2), alpha (k-1,))``.
    """
    k = len(points)
    if k < 2:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=np.uint8)
    seg = np.stack([points[:-1], points[1:]], axis=1)
    alpha = np.linspace(0.0, float(max_alpha), k - 1 + 1)[1:]
    return seg, alpha.astype(np.uint8)


def magnification(offsets: FloatArray, min_size: float) -> int:
    """The smallest factor of the 1-2-5 series (2, 5, 10, 20, 50, ...) that makes a shape of
    these ``offsets`` (mm, from its centre) at least ``min_size`` mm in its largest extent;
    1 if it already is (or is degenerate)."""
    size = float(np.max(np.hypot(offsets[:, 0], offsets[:, 1]))) if len(offsets) else 0.0
    if not np.isfinite(size) or size <= 0.0 or size >= min_size:
        return 1
    for decade in range(7):
        for m in (1, 2, 5):
            k = m * 10 ** decade
            if k > 1 and size * k >= min_size:
                return k
    return 10 ** 7


def magnification_of_matrix(L: FloatArray, min_size: float) -> int:
    """:func:`magnification` for the image of the unit circle under ``L`` (largest semi-axis
    = the largest singular value of L)."""
    size = float(np.linalg.norm(L, 2)) if np.all(np.isfinite(L)) else 0.0
    return magnification(np.array([[size, 0.0]]), min_size)


def recognised_outline(object_class: int, x: FloatArray, size: float) -> FloatArray:
    """The recognised object's outline in G, mm, from an estimate's class and size
    (:class:`~psn_daemon.messages.ObjectClass`): a CYLINDER's circle of radius ``size`` about
    ``(x[0], x[2])``, a PLANE's segment through its nearest point ``(x[0], x[2])``
    (:meth:`~psn_daemon.model.objects.Plane.outline`); empty (0, 2) otherwise."""
    if not np.isfinite(size) or not np.isfinite(x[[0, 2]]).all():
        return np.zeros((0, 2))
    if object_class == 1:
        return circle_strip(np.array([x[0], x[2]]), size)
    if object_class == 2:
        return Plane().outline(np.asarray(x, dtype=float))
    return np.zeros((0, 2))
