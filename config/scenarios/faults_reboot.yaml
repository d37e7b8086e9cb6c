# Fault injection: a watchdog reset at 1.0 s. The board sends its boot-loader noise (64 random
# bytes), then a LOG "boot"; its sequence number restarts at 0 and its µs clock at start_us, and
# it is idle until the host sends START again. The host must notice (seq reset, LOG, timestamp
# jump) and re-handshake.
spec: psn-scenario/1
name: faults_reboot
description: Watchdog reset at 1 s with boot-loader garbage
config: ../psn4.yaml
duration_s: 3.0
seed: 54
trajectory: {kind: stationary, q1: -5.0, q2: 80.0}
board:
  clock: {start_us: 4294000000}   # wraps 0.97 s after boot, then jumps back here at the reset
faults:
  reboots:
    - {at_s: 1.0, resume: false}
  garbage_at_boot_bytes: 64
