# Two cylinders (radius 18 mm) side by side, centres 40 mm apart across the palm (a 4 mm
# gap), approach to 75 mm and hold: the outer sensors see the near sides head-on, the inner
# ones the facing flanks obliquely. What it is for: an object outside every model; recognition
# must say UNKNOWN (within 0.3 s), not give a confident wrong estimate. The trajectory moves
# the midpoint of the two centres.
spec: psn-scenario/1
name: object_unknown_two_cylinders
description: Two cylinders (r = 18 mm, 40 mm apart) approach to q2 = 75 mm and hold
config: ../psn4.yaml
duration_s: 3.0
seed: 470
object: {kind: two_cylinders, radius: 18.0, separation: 40.0, axis_deg: 0.0}
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 0.0, q2: 115.0}
    - {t: 1.2, q1: 0.0, q2: 75.0}
    - {t: 3.0, q1: 0.0, q2: 75.0}
reflectance: {kind: constant, value: 0.8}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
