# A glossy ball (radius 30 mm) approaches to 70 mm and holds. Its surface reflects mostly in a
# narrow specular lobe (10 deg, 10 % diffuse) instead of eq. (1)'s cos(beta3 theta): bright to
# the sensor that meets it head-on, dark to the others. What it is for: an object outside
# every model; recognition must say UNKNOWN (within 0.3 s), not give a confident wrong estimate.
spec: psn-scenario/1
name: object_unknown_sphere
description: A specular ball (r = 30 mm) approaches to q2 = 70 mm and holds
config: ../psn4.yaml
duration_s: 3.0
seed: 430
object: {kind: sphere_specular, radius: 30.0, lobe_deg: 10.0, diffuse_fraction: 0.1}
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 0.0, q2: 115.0}
    - {t: 1.2, q1: 0.0, q2: 70.0}
    - {t: 3.0, q1: 0.0, q2: 70.0}
reflectance: {kind: constant, value: 0.8}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
