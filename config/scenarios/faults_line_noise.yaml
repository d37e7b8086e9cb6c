# Fault injection: a noisy USB line. Bit flips at 1 per 2000 bytes and 2 % of the SAMPLES frames
# lost, from 0.1 s to 2.9 s of scenario time (the handshake and the final STATUS stay clean).
# The host must count CRC/COBS errors and sequence gaps, salvage neighbouring frames, and go on.
spec: psn-scenario/1
name: faults_line_noise
description: Corrupted bytes and dropped SAMPLES frames on a stationary object
config: ../psn4.yaml
duration_s: 3.0
seed: 51
trajectory: {kind: stationary, q1: 5.0, q2: 70.0}
faults:
  corrupt: {byte_rate: 5.0e-4, from_s: 0.1, until_s: 2.9}
  drop: {frame_rate: 0.02, types: [samples], from_s: 0.1, until_s: 2.9}
