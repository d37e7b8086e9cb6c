# A cylinder of radius 15 mm (the config says 32.75 mm) approaches the palm and holds, its
# nearest surface about 50 mm from the palm. What it is for: the cylinder model with
# its radius estimated (psn-daemon experiments scores the radius, the class and the centre's
# error on it) and the recognition bank's radius cover; the truth is the mismatched fig2 law.
spec: psn-scenario/1
name: object_cylinder_r15
description: A cylinder of r = 15 mm approaches to q2 = 65 mm and holds
config: ../psn4.yaml
duration_s: 3.0
seed: 315
object: {kind: cylinder, radius: 15}
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 1.0, q2: 110}
    - {t: 1.2, q1: 0.0, q2: 65}
    - {t: 3.0, q1: 0.0, q2: 65}
reflectance: {kind: constant, value: 0.8}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
