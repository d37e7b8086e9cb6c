# A flat plate, wider than the field of view, facing the palm: it approaches and holds 57 mm
# away (its nearest point to the palm's centre at q1 = 0, q2 = 57 mm). What it is for: the flat
# surface model (psn-daemon experiments scores the nearest point and the class on it); today's
# cylinder-only filter calls this a cylinder centred near 109 mm. The trajectory moves the
# plate's nearest point to G's origin, so the normal is along (q1, q2).
spec: psn-scenario/1
name: object_plane
description: A plate facing the palm approaches to 57 mm and holds
config: ../psn4.yaml
duration_s: 3.0
seed: 357
object: {kind: plane}
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 0.0, q2: 100.0}
    - {t: 1.2, q1: 0.0, q2: 57.0}
    - {t: 3.0, q1: 0.0, q2: 57.0}
reflectance: {kind: constant, value: 0.8}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
