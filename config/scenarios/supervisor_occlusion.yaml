# A lost track and its re-acquisition: an object at 75 mm, and for 0.2 s something blocks the
# lines of sight of s1 and s2 (their signals fall to the noise). The supervisor loses the
# track and must lock again within 0.2 s of the signals returning.
spec: psn-scenario/1
name: supervisor_occlusion
description: An object at 75 mm; s1 and s2 occluded from 1.0 s to 1.2 s
config: ../psn4.yaml
duration_s: 3.0
seed: 176
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 0.0, q2: 75.0}
    - {t: 3.0, q1: 0.0, q2: 75.0}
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
  occlusions:
    - {channels: [0, 1], from_s: 1.0, until_s: 1.2}
