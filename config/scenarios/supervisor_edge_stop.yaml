# An object comes in obliquely and stops at the edge of the field, q1 = 20 mm, q2 = 120 mm (the
# field the supervisor must acquire in is |q1| <= 20 mm, q2 <= 120 mm), a grey surface.
spec: psn-scenario/1
name: supervisor_edge_stop
description: An object stops at the edge of the field (q1 = 20 mm, q2 = 120 mm), lambda 0.5
config: ../psn4.yaml
duration_s: 3.0
seed: 174
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 60.0, q2: 320.0}
    - {t: 0.3, q1: 60.0, q2: 320.0}
    - {t: 1.5, q1: 20.0, q2: 120.0}
    - {t: 3.0, q1: 20.0, q2: 120.0}
reflectance: {kind: constant, value: 0.5}
truth:
  kind: fig2
  noise_rms_mv: 1.0
  adc_lsb_mv: 0.25
  # The simulated heads' own eq. (1) parameters; config/psn4.yaml holds the filter's fit of
  # them (psn-daemon calibrate on config/scenarios/calibration_sweep.yaml, one sweep a sensor).
  betas:
    s1: [452000.0, 2.00, 1.00, 5.0]
    s2: [438000.0, 1.98, 1.02, 4.6]
    s3: [461000.0, 2.01, 0.98, 5.3]
    s4: [445000.0, 1.99, 1.01, 4.9]
