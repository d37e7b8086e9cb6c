# Paper Sec. 4.1, "Position Estimation": a stationary white cylinder in front of a stationary
# PSN. The filter starts >= 20 mm off in each axis (see psn_daemon/experiments/paper.py).
spec: psn-scenario/1
name: paper_4_1_stationary
description: Stationary white cylinder (paper Sec. 4.1, Fig. 4)
config: ../psn4.yaml          # the PSN whose layout and betas the world uses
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
