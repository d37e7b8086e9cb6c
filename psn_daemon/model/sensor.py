"""The sensor model, paper eq. (1), and its analytic partial derivatives.

    h(d, theta, lambda) = lambda * beta1 / (d + beta4)**beta2 * cos(beta3 * theta)      (1)

Units: ``d`` and ``beta4`` in mm, ``theta`` in rad, ``h`` and ``beta1 / mm**beta2`` in mV;
``lambda``, ``beta2`` and ``beta3`` are dimensionless. All functions broadcast over numpy arrays
and assume the caller has checked the domain (:func:`in_domain`).

Eq. (1)'s domain is ``d + beta4 > 0`` (the power of a non-positive base is undefined) and
``cos(beta3 * theta) > 0``: the signal is an intensity, and a calibrated ``beta3 > 1`` would make
it negative for ``|theta| > 90° / beta3`` (at a cylinder's grazing edge, where also
``dtheta/du`` grows without bound). Every object model (:mod:`psn_daemon.model.objects`) puts a
sensor outside either condition out of model, in each of its forms (the vectorised rows through
the ``cos(beta3 * theta)`` that :func:`response_state_partials` returns, the scalar rows by the
same test on theirs), so the filters' paths all agree on it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class Partials(NamedTuple):
    """Partial derivatives of eq. (1): ∂h/∂d (mV/mm), ∂h/∂theta (mV/rad), ∂h/∂lambda (mV),
    and ∂h/∂beta1..4 (used by calibration)."""

    d: FloatArray
    theta: FloatArray
    lam: FloatArray
    beta1: FloatArray
    beta2: FloatArray
    beta3: FloatArray
    beta4: FloatArray


def in_domain(d: ArrayLike, theta: ArrayLike, beta3: ArrayLike, beta4: ArrayLike
              ) -> NDArray[np.bool_]:
    """True where eq. (1) holds (module docstring): ``d + beta4 > 0`` and
    ``cos(beta3 * theta) > 0``."""
    with np.errstate(invalid="ignore"):
        return (np.asarray(d) + np.asarray(beta4) > 0.0) & (
            np.cos(np.asarray(beta3) * np.asarray(theta)) > 0.0)


def sensor_response(
    d: ArrayLike, theta: ArrayLike, lam: ArrayLike,
    beta1: ArrayLike, beta2: ArrayLike, beta3: ArrayLike, beta4: ArrayLike,
) -> FloatArray:
    """Eq. (1): the calibrated sensor signal in mV."""
    base = np.asarray(d, dtype=float) + beta4
    return np.asarray(lam) * np.asarray(beta1) * base ** (-np.asarray(beta2)) * np.cos(
        np.asarray(beta3) * theta)


def sensor_response_partials(
    d: ArrayLike, theta: ArrayLike, lam: ArrayLike,
    beta1: ArrayLike, beta2: ArrayLike, beta3: ArrayLike, beta4: ArrayLike,
) -> tuple[FloatArray, Partials]:
    """Eq. (1) and its analytic partial derivatives with respect to every argument."""
    d = np.asarray(d, dtype=float)
    theta = np.asarray(theta, dtype=float)
    lam = np.asarray(lam, dtype=float)
    b1, b2, b3, b4 = (np.asarray(b, dtype=float) for b in (beta1, beta2, beta3, beta4))
    h, dh_dd, dh_dth, dh_dlam, _ = response_state_partials(d, theta, lam, b1, b2, b3, b4)
    base = d + b4
    g = b1 * base ** (-b2)
    c = np.cos(b3 * theta)
    s = np.sin(b3 * theta)
    return h, Partials(
        d=dh_dd,
        theta=dh_dth,
        lam=dh_dlam,
        beta1=lam * base ** (-b2) * c,
        beta2=-h * np.log(base),
        beta3=-lam * g * theta * s,
        beta4=dh_dd,
    )


def response_state_partials(
    d: FloatArray, theta: FloatArray, lam: ArrayLike | float,
    b1: FloatArray, b2: FloatArray, b3: FloatArray, b4: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Eq. (1) and its partials with respect to what the filter's state moves: ``h`` (mV),
    ``∂h/∂d`` (mV/mm), ``∂h/∂theta`` (mV/rad), ``∂h/∂lambda`` (mV), and ``cos(beta3 * theta)``,
    whose sign is the angular half of the domain (the caller masks ``<= 0``; module docstring).
    Float arrays in, no conversion (the measurement function's hot path); every object model's
    vectorised h and H (:mod:`psn_daemon.model.objects`) goes through this one."""
    base = d + b4
    g = b1 * base ** (-b2)            # distance term, mV
    bt = b3 * theta
    c = np.cos(bt)
    h = lam * g * c
    return h, -b2 * h / base, -lam * g * b3 * np.sin(bt), g * c, c
