# A sensor sticks while an object is tracked: the object comes in and sways slowly at about
# 80 mm; at 2.0 s sensor s3 (channel 2) freezes at the value it read then. The supervisor must
# notice (identical readings) and go on with the other three.
spec: psn-scenario/1
name: supervisor_stuck
description: Sensor s3 sticks at 2 s while an object sways at 80 mm
config: ../psn4.yaml
duration_s: 5.0
seed: 175
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 5.0, q2: 320.0}
    - {t: 0.2, q1: 5.0, q2: 320.0}
    - {t: 1.2, q1: 5.0, q2: 80.0}
    - {t: 2.5, q1: -5.0, q2: 85.0}
    - {t: 3.5, q1: 8.0, q2: 75.0}
    - {t: 5.0, q1: 0.0, q2: 80.0}
reflectance: {kind: constant, value: 0.8}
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
faults:
  stuck:
    - {channel: 2, at_s: 2.0}
