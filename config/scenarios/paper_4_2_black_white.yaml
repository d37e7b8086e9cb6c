# Paper Sec. 4.2, "Reflectance Gain Estimation": a stationary cylinder wrapped in a black band
# (lambda ~ 0.2, the worst case) that is slipped off at t = 10 s to reveal white paper.
spec: psn-scenario/1
name: paper_4_2_black_white
description: Stationary cylinder, black band removed at 10 s (paper Sec. 4.2, Fig. 5)
config: ../psn4.yaml
duration_s: 20.0
seed: 42
trajectory:
  kind: stationary
  q1: -4.0                    # mm
  q2: 65.0                    # mm
reflectance:
  kind: step
  before: 0.2                 # black paper
  after: 1.0                  # white bond paper
  t_s: 10.0
  rise_s: 0.0                 # an ideal step: the worst case for the filter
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
