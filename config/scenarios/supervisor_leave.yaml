# An object held in the field leaves: 2 s at q2 = 90 mm, then away to 300 mm within 0.5 s, where
# every sensor is at its noise floor. The supervisor must say LOST (then NO_OBJECT) within 50 ms
# of the signals reaching the floor, not coast outwards.
spec: psn-scenario/1
name: supervisor_leave
description: An object at 90 mm for 2 s leaves to 300 mm within 0.5 s
config: ../psn4.yaml
duration_s: 4.0
seed: 172
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 0.0, q2: 90.0}
    - {t: 2.0, q1: 0.0, q2: 90.0}
    - {t: 2.5, q1: 0.0, q2: 300.0}
    - {t: 4.0, q1: 0.0, q2: 300.0}
reflectance: {kind: constant, value: 1.0}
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
