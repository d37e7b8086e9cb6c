# No object for ten minutes: sensor noise, ambient-light steps (every channel or some, from
# darkness to the front end's overload) and sensors that stick for a while, on a schedule drawn
# once at random (seed 1717) and written out here. The supervisor must never report TRACKING:
# `psn-daemon experiments` runs it offline. The front end rejects ambient light half as well as
# the default board (ambient_rejection 0.004, -48 dB), so that steps which do not overload it
# still move the residual by up to 12 mV, twice the presence threshold.
spec: psn-scenario/1
name: supervisor_no_object_10min
description: Ten minutes with no object, ambient-light steps and stuck sensors
config: ../psn4.yaml
duration_s: 600.0
seed: 179
trajectory: {kind: stationary, q1: 0.0, q2: 900.0}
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
board:
  electronics: {ambient_rejection: 0.004}
faults:
  ambient_steps:
    - {at_s: 5.0, ambient_mv: 400.0, channels: [2]}
    - {at_s: 13.4, ambient_mv: 0.0, channels: [2]}
    - {at_s: 21.6, ambient_mv: 400.0}
    - {at_s: 25.7, ambient_mv: 2800.0, channels: [1]}
    - {at_s: 41.7, ambient_mv: 6000.0, channels: [0]}
    - {at_s: 53.7, ambient_mv: 2800.0}
    - {at_s: 69.3, ambient_mv: 6000.0, channels: [0, 2]}
    - {at_s: 82.6, ambient_mv: 2800.0}
    - {at_s: 94.8, ambient_mv: 4500.0, channels: [0, 2, 3]}
    - {at_s: 105.0, ambient_mv: 4500.0, channels: [0, 1]}
    - {at_s: 119.3, ambient_mv: 400.0, channels: [0, 1, 3]}
    - {at_s: 135.1, ambient_mv: 400.0, channels: [2]}
    - {at_s: 149.8, ambient_mv: 2800.0, channels: [1, 2]}
    - {at_s: 158.0, ambient_mv: 1500.0, channels: [0, 1, 2]}
    - {at_s: 162.9, ambient_mv: 6000.0}
    - {at_s: 172.9, ambient_mv: 2800.0, channels: [0, 1, 3]}
    - {at_s: 186.5, ambient_mv: 1500.0, channels: [1, 2, 3]}
    - {at_s: 196.1, ambient_mv: 0.0}
    - {at_s: 211.5, ambient_mv: 400.0, channels: [0, 2, 3]}
    - {at_s: 223.3, ambient_mv: 1500.0}
    - {at_s: 232.1, ambient_mv: 400.0, channels: [1]}
    - {at_s: 247.8, ambient_mv: 6000.0, channels: [1, 2]}
    - {at_s: 252.5, ambient_mv: 9000.0, channels: [0, 2]}
    - {at_s: 266.1, ambient_mv: 9000.0}
    - {at_s: 281.2, ambient_mv: 0.0, channels: [0, 2, 3]}
    - {at_s: 291.8, ambient_mv: 1500.0, channels: [1]}
    - {at_s: 298.2, ambient_mv: 9000.0}
    - {at_s: 306.7, ambient_mv: 400.0}
    - {at_s: 314.9, ambient_mv: 0.0, channels: [2, 3]}
    - {at_s: 319.2, ambient_mv: 400.0, channels: [0, 3]}
    - {at_s: 326.8, ambient_mv: 2800.0, channels: [1, 2, 3]}
    - {at_s: 339.4, ambient_mv: 1500.0, channels: [0, 1, 3]}
    - {at_s: 355.1, ambient_mv: 0.0, channels: [0, 1, 2]}
    - {at_s: 360.2, ambient_mv: 1500.0, channels: [0, 2]}
    - {at_s: 372.6, ambient_mv: 6000.0}
    - {at_s: 377.3, ambient_mv: 400.0, channels: [2]}
    - {at_s: 392.3, ambient_mv: 4500.0, channels: [1]}
    - {at_s: 405.7, ambient_mv: 1500.0}
    - {at_s: 411.7, ambient_mv: 400.0}
    - {at_s: 423.8, ambient_mv: 0.0, channels: [1, 2]}
    - {at_s: 432.5, ambient_mv: 1500.0, channels: [0, 1, 2]}
    - {at_s: 444.4, ambient_mv: 400.0}
    - {at_s: 455.5, ambient_mv: 6000.0}
    - {at_s: 466.0, ambient_mv: 2800.0}
    - {at_s: 470.4, ambient_mv: 400.0, channels: [3]}
    - {at_s: 484.5, ambient_mv: 6000.0, channels: [0, 2, 3]}
    - {at_s: 489.8, ambient_mv: 1500.0}
    - {at_s: 498.4, ambient_mv: 400.0}
    - {at_s: 511.8, ambient_mv: 4500.0, channels: [1, 3]}
    - {at_s: 526.4, ambient_mv: 6000.0}
    - {at_s: 537.4, ambient_mv: 1500.0, channels: [1]}
    - {at_s: 549.6, ambient_mv: 1500.0, channels: [2]}
    - {at_s: 554.1, ambient_mv: 9000.0, channels: [0, 1]}
    - {at_s: 564.0, ambient_mv: 4500.0, channels: [0, 1]}
    - {at_s: 575.9, ambient_mv: 9000.0}
    - {at_s: 585.4, ambient_mv: 0.0}
    - {at_s: 594.4, ambient_mv: 1500.0, channels: [0, 1, 2]}
  stuck:
    - {channel: 0, at_s: 10.0, until_s: 12.3}
    - {channel: 3, at_s: 36.9, until_s: 41.2, value_mv: 40.7}
    - {channel: 0, at_s: 45.2, until_s: 50.4, value_mv: 74.8}
    - {channel: 1, at_s: 74.5, until_s: 80.5}
    - {channel: 3, at_s: 88.1, until_s: 93.0, value_mv: 75.4}
    - {channel: 3, at_s: 97.8, until_s: 100.0}
    - {channel: 2, at_s: 114.7, until_s: 125.8, value_mv: 7.1}
    - {channel: 1, at_s: 133.4, until_s: 138.0, value_mv: 11.1}
    - {channel: 2, at_s: 157.3, until_s: 167.7}
    - {channel: 2, at_s: 177.1, until_s: 187.9, value_mv: 6.4}
    - {channel: 3, at_s: 191.4, until_s: 194.2, value_mv: 33.9}
    - {channel: 0, at_s: 201.8, until_s: 209.0, value_mv: 12.4}
    - {channel: 2, at_s: 221.5, until_s: 231.5, value_mv: 56.2}
    - {channel: 1, at_s: 240.0, until_s: 249.9, value_mv: 28.8}
    - {channel: 2, at_s: 249.3, until_s: 254.9, value_mv: 57.1}
    - {channel: 0, at_s: 262.1, until_s: 264.2, value_mv: 68.5}
    - {channel: 0, at_s: 276.4, until_s: 287.2}
    - {channel: 2, at_s: 287.5, until_s: 292.5}
    - {channel: 3, at_s: 300.2, until_s: 307.3}
    - {channel: 3, at_s: 322.3, until_s: 326.0, value_mv: 58.4}
    - {channel: 2, at_s: 342.4, until_s: 349.1, value_mv: 32.3}
    - {channel: 2, at_s: 362.6, until_s: 372.5}
    - {channel: 2, at_s: 371.8, until_s: 381.9, value_mv: 27.6}
    - {channel: 0, at_s: 388.0, until_s: 394.6, value_mv: 12.0}
    - {channel: 3, at_s: 406.1, until_s: 414.9, value_mv: 11.6}
    - {channel: 2, at_s: 417.4, until_s: 425.4}
    - {channel: 1, at_s: 447.1, until_s: 449.6, value_mv: 73.9}
    - {channel: 3, at_s: 464.6, until_s: 466.8}
    - {channel: 2, at_s: 490.1, until_s: 500.4, value_mv: 42.2}
    - {channel: 1, at_s: 510.4, until_s: 520.9, value_mv: 58.0}
    - {channel: 1, at_s: 527.2, until_s: 531.5}
    - {channel: 2, at_s: 551.8, until_s: 558.8, value_mv: 45.7}
    - {channel: 2, at_s: 578.8, until_s: 587.7, value_mv: 24.4}
