"""The simulated world's *true* sensor response, deliberately not the filter's eq. (1).

The EKF models each sensor by eq. (1),

    h = lambda * beta1 / (d + beta4)**beta2 * cos(beta3 * theta),                        (1)

with ``theta, d`` from eq. (2). The paper's Fig. 2 shows that real sensors depart from it:
systematically and strongly beyond about ±65° and below about 10 mm, slightly elsewhere. A
simulation whose truth *is* eq. (1) would hide exactly the errors the paper's filter had to be
robust to, so the default truth (``kind: fig2``) is

    h_true = lambda * beta1 / (d + beta4)**beta2 * A(theta) * N(d) * B(d)

- ``A(theta) = max(cos(beta3 theta), 0)**p * L(theta) / L(0)``: a non-Lambertian surface
  (``p`` = ``angle_exponent`` > 1 darkens oblique views a little) whose response collapses
  beyond the knee ``theta_k`` (``angle_knee_deg``, logistic of width ``angle_knee_width_deg``),
  where the beam's footprint slides off the curved surface: ``L(theta) = 1 / (1 +
  exp((|theta| - theta_k) / width))``.
- ``N(d) = 1 - exp(-(d / d_nf)**2)``: near-field roll-off. Emitter and receiver sit side by
  side, so at short range the lit spot leaves the receiver's field of view and the signal
  falls below the inverse-power law (``d_nf`` = ``near_field_mm``); it is 0 at contact.
- ``B(d) = 1 + b * tanh((d - d_ref) / s)``: a small smooth distance-dependent bias (``b`` =
  ``distance_bias``), what remains of a least-squares fit of eq. (1) in the calibrated region.

``kind: eq1`` makes the truth exactly eq. (1) (for calibration round trips). Both kinds are
zero where the line of sight misses the object (for a cylinder ``|u| >= r``; with kind fig2 the
response tends to zero there continuously) and at or behind contact (``d <= 0``). The object's
shape (:mod:`psn_daemon.sim.objects`) gives ``d, theta``; a glossy shape brings its own angle
law in place of ``cos(beta3 theta)`` (and of ``A``'s Lambertian factor; the knee stays).

Noise (``noise_rms_mv``, white, Gaussian) and ADC quantisation (``adc_lsb_mv``, clipped to
``[0, adc_full_scale_mv]``) model the offline path; the simulated board adds its own
electronics instead. Units: mm, rad, mV (referred to unity gain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from psn_daemon.model.sensor import sensor_response

FloatArray = NDArray[np.float64]
TruthKind = Literal["fig2", "eq1"]


@dataclass(frozen=True)
class TruthParams:
    """Parameters of the true response (see the module docstring for the formula).

    :param kind: ``fig2`` (eq. (1) with Fig. 2-like systematic errors) or ``eq1`` (exactly eq. (1)).
    :param noise_rms_mv: white Gaussian noise per sample, mV rms.
    :param adc_lsb_mv: quantisation step of the offline path, mV (0: none).
    :param adc_full_scale_mv: clip level of the offline path, mV.
    :param angle_exponent: p of A(theta), dimensionless (fig2 only).
    :param angle_knee_deg, angle_knee_width_deg: the knee of A(theta), degrees (fig2 only).
    :param near_field_mm: d_nf of N(d), mm (fig2 only).
    :param distance_bias: b of B(d), relative (fig2 only).
    :param distance_bias_ref_mm, distance_bias_scale_mm: d_ref and s of B(d), mm (fig2 only).
    :param betas: per-sensor ``(beta1..beta4)`` of the truth, by sensor name, overriding the
        config's (a sensor whose config calibration is off); absent names use the config's.
    """

    kind: TruthKind = "fig2"
    noise_rms_mv: float = 1.0
    adc_lsb_mv: float = 0.25
    adc_full_scale_mv: float = 5000.0
    angle_exponent: float = 1.1
    angle_knee_deg: float = 72.0
    angle_knee_width_deg: float = 3.0
    near_field_mm: float = 6.0
    distance_bias: float = 0.02
    distance_bias_ref_mm: float = 60.0
    distance_bias_scale_mm: float = 60.0
    betas: dict[str, tuple[float, float, float, float]] = field(default_factory=dict, compare=False)


@dataclass(frozen=True, eq=False)
class TruthModel:
    """The true response of m sensors with per-sensor ``beta`` (shape (m, 4)). ``radius`` (mm) is
    the cylinder of :meth:`response_uw` (a sensor-frame calibration object); the world's other
    shapes (:mod:`psn_daemon.sim.objects`) come in through :meth:`response_dtheta`. All methods
    broadcast; the sensor axis is the last one."""

    params: TruthParams
    beta: FloatArray
    radius: float

    @property
    def m(self) -> int:
        return int(self.beta.shape[0])

    def response_uw(self, u: ArrayLike, w: ArrayLike, lam: ArrayLike,
                    sensor: int | None = None) -> FloatArray:
        """Noiseless true signal (mV) for a cylinder centre at ``(u, w)`` mm in a sensor's frame.

        With ``sensor`` = None, ``u, w, lam`` broadcast against the sensor axis (last axis,
        length m); with an index, every element is that one sensor (calibration sweeps).
        """
        u = np.asarray(u, dtype=float)
        w = np.asarray(w, dtype=float)
        r = self.radius
        hit = np.abs(u) < r
        uc = np.where(hit, u, 0.0)
        theta = np.arcsin(uc / r)                              # eq. (2)
        d = w - np.sqrt(r * r - uc * uc)                       # eq. (2): w - r cos(theta)
        return self.response_dtheta(np.where(hit, d, np.inf), theta, lam, sensor)

    def response_dtheta(self, d: ArrayLike, theta: ArrayLike, lam: ArrayLike,
                        sensor: int | None = None, angle: FloatArray | None = None) -> FloatArray:
        """Noiseless true signal (mV) of a surface at distance ``d`` (mm, along the line of
        sight; ``inf`` where it misses, ``<= 0`` at contact: both give 0) seen at incidence
        ``theta`` (rad). ``angle`` (same shape) replaces eq. (1)'s ``cos(beta3 theta)`` with a
        surface's own angle law (a glossy object); None keeps the diffuse one. Broadcasting as
        :meth:`response_uw`."""
        b = self.beta if sensor is None else self.beta[sensor]
        d = np.asarray(d, dtype=float)
        theta = np.asarray(theta, dtype=float)
        ok = np.isfinite(d) & (d > 0.0) & (d + b[..., 3] > 0.0)
        d_safe = np.where(ok, d, 1.0)
        if self.params.kind == "eq1":
            if angle is None:
                h = sensor_response(d_safe, theta, lam, b[..., 0], b[..., 1], b[..., 2], b[..., 3])
            else:
                h = np.asarray(lam) * b[..., 0] * (d_safe + b[..., 3]) ** (-b[..., 1]) * angle
        else:
            h = self._fig2(d_safe, theta, np.asarray(lam, dtype=float), b, angle)
        return np.where(ok, h, 0.0)

    def _fig2(self, d: FloatArray, theta: FloatArray, lam: FloatArray, b: FloatArray,
              angle_law: FloatArray | None = None) -> FloatArray:
        p = self.params
        radial = lam * b[..., 0] * (d + b[..., 3]) ** (-b[..., 1])
        knee = math.radians(p.angle_knee_deg)
        width = math.radians(p.angle_knee_width_deg)
        logistic0 = 1.0 / (1.0 + math.exp(-knee / width))
        logistic = 1.0 / (1.0 + np.exp((np.abs(theta) - knee) / width))
        lambert = (np.maximum(np.cos(b[..., 2] * theta), 0.0) ** p.angle_exponent
                   if angle_law is None else angle_law)
        angle = lambert * logistic / logistic0
        near = -np.expm1(-(d / p.near_field_mm) ** 2)
        bias = 1.0 + p.distance_bias * np.tanh((d - p.distance_bias_ref_mm) / p.distance_bias_scale_mm)
        return radial * angle * near * bias

    def digitise(self, h: ArrayLike, rng: np.random.Generator) -> FloatArray:
        """Add white noise and quantise: the offline path from a true signal to a sample, mV."""
        h = np.asarray(h, dtype=float)
        p = self.params
        y = h + rng.normal(0.0, p.noise_rms_mv, size=h.shape) if p.noise_rms_mv > 0 else h.copy()
        if p.adc_lsb_mv > 0.0:
            y = np.round(y / p.adc_lsb_mv) * p.adc_lsb_mv
        return np.clip(y, 0.0, p.adc_full_scale_mv)
