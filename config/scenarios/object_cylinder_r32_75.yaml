# A cylinder of the config's own radius, 32.75 mm (the baseline), approaches the palm and holds, its
# nearest surface about 37.25 mm from the palm. What it is for: the cylinder model with
# its radius estimated (psn-daemon experiments scores the radius, the class and the centre's
# error on it) and the recognition bank's radius cover; the truth is the mismatched fig2 law.
spec: psn-scenario/1
name: object_cylinder_r32_75
description: A cylinder of r = 32.75 mm approaches to q2 = 70 mm and holds
config: ../psn4.yaml
duration_s: 3.0
seed: 332
object: {kind: cylinder, radius: 32.75}
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 2.0, q2: 115}
    - {t: 1.2, q1: -2.0, q2: 70}
    - {t: 3.0, q1: -2.0, q2: 70}
reflectance: {kind: constant, value: 0.8}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
