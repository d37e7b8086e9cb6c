"""The simulated world's object shapes: where each sensor's line of sight meets the object.

This is the truth's own geometry, written independently of the filter's models in
:mod:`psn_daemon.model` so that it stays a check on them: every shape is *ray-cast*. A sensor's
line of sight is the ray ``s + t a`` (``s`` the centre of its face in G, ``a = (cos alpha,
sin alpha)``, ``t >= 0`` in mm); the truth needs, per sensor,

- ``d``: the distance (mm) from the sensor's face to the first point where the ray enters the
  object (``inf`` where the ray misses it, ``0`` where the sensor touches or is inside it), and
- ``theta``: the angle (rad) between the reversed ray ``-a`` and the surface's outward normal
  at that point (the incidence angle of eq. (2)).

Each shape is placed by a *reference point* ``(q1, q2)`` in G that the scenario's trajectory
moves and the simulated board reports in SIM_TRUTH:

========================  ========================================================================
shape                     reference point and pose
========================  ========================================================================
:class:`Cylinder`         the centre (as eq. (2)); radius ``radius``
:class:`Plane`            the plane's nearest point to G's origin (the palm's centre): its
                          outward normal is ``(q1, q2) / |(q1, q2)|``, so a plate facing the palm
                          at distance D is ``(0, D)`` and one tilted by ``phi`` is
                          ``D (sin phi, cos phi)``
:class:`Edge`             the vertex where the two faces of a box meet; ``bisector_deg`` is the
                          direction from it into the box, ``opening_deg`` the box's angle there
:class:`SphereSpecular`   the centre; the sensors' plane cuts it in a circle of ``radius``
:class:`TwoCylinders`     the midpoint between the two centres, ``separation`` apart along
                          ``axis_deg``
========================  ========================================================================

Angles in the shapes' fields are degrees counter-clockwise from G's x-axis (as a sensor's
``alpha_deg``); everything else is mm and rad. All functions broadcast ``q1, q2`` (shape
``(..., m)``) against the sensor arrays (shape ``(m,)``). Pure maths, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
ObjectKind = Literal["cylinder", "plane", "edge", "sphere_specular", "two_cylinders"]
OBJECT_KINDS: tuple[str, ...] = ("cylinder", "plane", "edge", "sphere_specular", "two_cylinders")


@dataclass(frozen=True, eq=False)
class Rays:
    """The sensors' lines of sight in G: face centres ``sx, sy`` (mm) and unit directions
    ``cx, cy`` (``cos alpha, sin alpha``), each of shape (m,)."""

    sx: FloatArray
    sy: FloatArray
    cx: FloatArray
    cy: FloatArray


class Shape(Protocol):
    """An object the rays can hit: ``cast`` gives ``(d, theta)`` per sensor (module docstring)."""

    kind: str

    def cast(self, q1: ArrayLike, q2: ArrayLike, rays: Rays) -> tuple[FloatArray, FloatArray]: ...

    def angle_factor(self, theta: FloatArray, beta3: FloatArray) -> FloatArray | None:
        """The surface's own angle law replacing eq. (1)'s ``cos(beta3 theta)``, or None to keep
        the truth's (diffuse paper)."""
        ...


# -- ray casts --------------------------------------------------------------------------------


def cast_circle(cx: ArrayLike, cy: ArrayLike, r: float, rays: Rays) -> tuple[FloatArray, FloatArray]:
    """Ray against a circle of centre ``(cx, cy)`` (G, mm) and radius ``r`` mm.

    In the sensor's frame the centre is at lateral ``u`` and range ``w``; the ray meets the
    circle where ``|u| < r``, first at ``t = w - sqrt(r^2 - u^2)``, with ``theta = asin(u / r)``
    (the same relation as eq. (2), reached here from the intersection). ``d = 0`` where the face
    is inside the circle (``t <= 0 < w + sqrt(...)``), ``inf`` where it misses or lies behind.
    """
    dx = np.asarray(cx, dtype=float) - rays.sx
    dy = np.asarray(cy, dtype=float) - rays.sy
    w = rays.cx * dx + rays.cy * dy
    u = -rays.cy * dx + rays.cx * dy
    hit = np.abs(u) < r
    uc = np.where(hit, u, 0.0)
    root = np.sqrt(r * r - uc * uc)
    t_in = w - root
    behind = w + root <= 0.0
    d = np.where(~hit | behind, np.inf, np.maximum(t_in, 0.0))
    return d, np.arcsin(uc / r)


def cast_line(px: ArrayLike, py: ArrayLike, nx: ArrayLike, ny: ArrayLike,
              rays: Rays) -> tuple[FloatArray, FloatArray]:
    """Ray against the unbounded line through ``(px, py)`` with outward unit normal ``(nx, ny)``
    (the side the sensors are on). ``d = 0`` where the face is on or behind the line."""
    nx = np.asarray(nx, dtype=float)
    ny = np.asarray(ny, dtype=float)
    gap = (np.asarray(px, dtype=float) - rays.sx) * nx + (np.asarray(py, dtype=float) - rays.sy) * ny
    cos_in = -(rays.cx * nx + rays.cy * ny)        # cos of the angle between -a and n
    facing = cos_in > 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(facing, -gap / np.where(facing, cos_in, 1.0), np.inf)
    d = np.where(gap >= 0.0, 0.0, t)                # gap >= 0: the face is at or past the line
    return d, np.arccos(np.clip(cos_in, -1.0, 1.0))


def cast_segment(vx: ArrayLike, vy: ArrayLike, ex: float | FloatArray, ey: float | FloatArray,
                 length: float, nx: float | FloatArray, ny: float | FloatArray,
                 rays: Rays) -> tuple[FloatArray, FloatArray]:
    """Ray against the segment ``v + s e``, ``0 <= s <= length`` (``e`` a unit vector), seen from
    the side of its outward normal ``n`` only (a face of a solid). Misses give ``inf``."""
    vx = np.asarray(vx, dtype=float)
    vy = np.asarray(vy, dtype=float)
    # s_face + t a = v + s e  ->  t a - s e = v - s_face, solved by Cramer's rule
    det = -rays.cx * ey + rays.cy * ex
    bx, by = vx - rays.sx, vy - rays.sy
    ok = np.abs(det) > 1e-12
    dd = np.where(ok, det, 1.0)
    t = (-bx * ey + by * ex) / dd
    s = (rays.cx * by - rays.cy * bx) / dd
    cos_in = -(rays.cx * nx + rays.cy * ny)
    hit = ok & (t >= 0.0) & (s >= 0.0) & (s <= length) & (cos_in > 0.0)
    return np.where(hit, t, np.inf), np.arccos(np.clip(cos_in, -1.0, 1.0))


def _nearer(a: tuple[FloatArray, FloatArray], b: tuple[FloatArray, FloatArray]
            ) -> tuple[FloatArray, FloatArray]:
    """Per sensor, the hit of ``a`` or ``b`` that lies nearer along the line of sight."""
    take_b = b[0] < a[0]
    return np.where(take_b, b[0], a[0]), np.where(take_b, b[1], a[1])


def _unit(deg: float) -> tuple[float, float]:
    rad = math.radians(deg)
    return math.cos(rad), math.sin(rad)


# -- shapes -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cylinder:
    """A cylinder with its axis normal to the sensors' plane, seen as a circle; ``radius`` mm."""

    radius: float
    kind: str = "cylinder"

    def cast(self, q1: ArrayLike, q2: ArrayLike, rays: Rays) -> tuple[FloatArray, FloatArray]:
        return cast_circle(q1, q2, self.radius, rays)

    def angle_factor(self, theta: FloatArray, beta3: FloatArray) -> FloatArray | None:
        return None


@dataclass(frozen=True)
class Plane:
    """A flat surface wider than the field of view (a plate), placed by its nearest point to
    G's origin. A nearest point at the origin itself is contact (every ``d`` is 0)."""

    kind: str = "plane"

    def cast(self, q1: ArrayLike, q2: ArrayLike, rays: Rays) -> tuple[FloatArray, FloatArray]:
        q1 = np.asarray(q1, dtype=float)
        q2 = np.asarray(q2, dtype=float)
        dist = np.hypot(q1, q2)
        safe = np.where(dist > 0.0, dist, 1.0)
        # the outward normal points back towards the palm, away from the plate's far side
        d, theta = cast_line(q1, q2, -q1 / safe, -q2 / safe, rays)
        return np.where(dist > 0.0, d, 0.0), theta

    def angle_factor(self, theta: FloatArray, beta3: FloatArray) -> FloatArray | None:
        return None


@dataclass(frozen=True)
class Edge:
    """Two faces of a box meeting at a vertex (the reference point) at ``opening_deg``, each
    ``face_length`` mm long, the box lying around ``bisector_deg`` from the vertex. With the
    default 90 deg opening and bisector 90 deg, a box's corner points straight at the palm."""

    opening_deg: float = 90.0
    bisector_deg: float = 90.0
    face_length: float = 80.0
    kind: str = "edge"

    def faces(self) -> tuple[tuple[float, float, float, float], ...]:
        """``(ex, ey, nx, ny)`` of the two faces: direction from the vertex, outward normal."""
        half = self.opening_deg / 2.0
        out = []
        for sign in (1.0, -1.0):
            ex, ey = _unit(self.bisector_deg + sign * half)
            # the outward normal turns away from the box's interior (towards -sign of the turn)
            nx, ny = (-ey, ex) if sign > 0 else (ey, -ex)
            out.append((ex, ey, nx, ny))
        return tuple(out)

    def cast(self, q1: ArrayLike, q2: ArrayLike, rays: Rays) -> tuple[FloatArray, FloatArray]:
        (e1x, e1y, n1x, n1y), (e2x, e2y, n2x, n2y) = self.faces()
        a = cast_segment(q1, q2, e1x, e1y, self.face_length, n1x, n1y, rays)
        b = cast_segment(q1, q2, e2x, e2y, self.face_length, n2x, n2y, rays)
        return _nearer(a, b)

    def angle_factor(self, theta: FloatArray, beta3: FloatArray) -> FloatArray | None:
        return None


@dataclass(frozen=True)
class SphereSpecular:
    """A glossy ball: a circle of ``radius`` mm in the sensors' plane whose surface reflects
    mostly in a specular lobe, ``A(theta) = k exp(-theta^2 / (2 sigma^2)) + (1 - k)
    max(cos theta, 0)`` (``k = 1 - diffuse_fraction``, ``sigma`` = ``lobe_deg``), instead of
    eq. (1)'s ``cos(beta3 theta)``: bright where the beam meets it head-on, dark a few
    degrees off. Outside every model of the filter on purpose."""

    radius: float = 30.0
    lobe_deg: float = 10.0
    diffuse_fraction: float = 0.1
    kind: str = "sphere_specular"

    def cast(self, q1: ArrayLike, q2: ArrayLike, rays: Rays) -> tuple[FloatArray, FloatArray]:
        return cast_circle(q1, q2, self.radius, rays)

    def angle_factor(self, theta: FloatArray, beta3: FloatArray) -> FloatArray | None:
        sigma = math.radians(self.lobe_deg)
        k = 1.0 - self.diffuse_fraction
        return k * np.exp(-0.5 * (theta / sigma) ** 2) + (1.0 - k) * np.maximum(np.cos(theta), 0.0)


@dataclass(frozen=True)
class TwoCylinders:
    """Two cylinders side by side, centres ``separation`` mm apart along ``axis_deg`` about the
    reference point (their midpoint), radii ``radii``; each sensor sees whichever surface its
    line of sight meets first. Outside every model of the filter on purpose."""

    radii: tuple[float, float] = (20.0, 20.0)
    separation: float = 50.0
    axis_deg: float = 0.0
    kind: str = "two_cylinders"

    def centres(self, q1: ArrayLike, q2: ArrayLike
                ) -> tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]:
        ex, ey = _unit(self.axis_deg)
        h = self.separation / 2.0
        q1 = np.asarray(q1, dtype=float)
        q2 = np.asarray(q2, dtype=float)
        return (q1 - h * ex, q2 - h * ey), (q1 + h * ex, q2 + h * ey)

    def cast(self, q1: ArrayLike, q2: ArrayLike, rays: Rays) -> tuple[FloatArray, FloatArray]:
        (ax, ay), (bx, by) = self.centres(q1, q2)
        return _nearer(cast_circle(ax, ay, self.radii[0], rays),
                       cast_circle(bx, by, self.radii[1], rays))

    def angle_factor(self, theta: FloatArray, beta3: FloatArray) -> FloatArray | None:
        return None
