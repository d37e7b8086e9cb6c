# An object passes by: it crosses the field sideways at q2 = 80 mm and 100 mm/s, entering from
# beyond the outer sensors' lines of sight (q1 = -110 mm: no signal) and leaving on the far side.
spec: psn-scenario/1
name: supervisor_pass_by
description: An object crosses the field laterally at q2 = 80 mm, 100 mm/s
config: ../psn4.yaml
duration_s: 3.0
seed: 173
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: -110.0, q2: 80.0}
    - {t: 0.2, q1: -110.0, q2: 80.0}
    - {t: 2.4, q1: 110.0, q2: 80.0}
    - {t: 3.0, q1: 110.0, q2: 80.0}
reflectance: {kind: constant, value: 0.7}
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
