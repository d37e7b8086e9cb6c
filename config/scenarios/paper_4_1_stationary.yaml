# Paper Sec. 4.1, "Position Estimation": a stationary white cylinder in front of a stationary
# PSN. The filter starts >= 20 mm off in each axis (see psn_daemon/experiments/paper.py).
spec: psn-scenario/1
name: paper_4_1_stationary
description: Stationary white cylinder (paper Sec. 4.1, Fig. 4)
config: ../psn4.yaml          # the PSN whose layout the world uses (its heads: truth.betas)
duration_s: 10.0
seed: 41
trajectory:
  kind: stationary
  q1: 5.0                     # mm, in the gripper frame G
  q2: 70.0                    # mm
reflectance:
  kind: constant
  value: 1.0                  # white bond paper, the calibration surface (Sec. 2.2)
truth:
  kind: fig2                  # eq. (1) with Fig. 2-like systematic errors
  noise_rms_mv: 1.0
  adc_lsb_mv: 0.25
  # The simulated heads' own eq. (1) parameters; config/psn4.yaml holds the filter's fit of
  # them (psn-daemon calibrate on config/scenarios/calibration_sweep.yaml, one sweep a sensor).
  betas:
    s1: [452000.0, 2.00, 1.00, 5.0]
    s2: [438000.0, 1.98, 1.02, 4.6]
    s3: [461000.0, 2.01, 0.98, 5.3]
    s4: [445000.0, 1.99, 1.01, 4.9]
