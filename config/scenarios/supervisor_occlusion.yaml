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
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
faults:
  occlusions:
    - {channels: [0, 1], from_s: 1.0, until_s: 1.2}
