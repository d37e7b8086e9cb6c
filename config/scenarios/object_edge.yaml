# The corner of a box (two faces meeting at 90 deg, each 80 mm long), pointing at the palm: it
# approaches to 60 mm and holds, turned 15 deg so that its faces are seen at different angles.
# What it is for: the edge/corner geometry, which the analysis in docs/observability.md asks
# whether four sensors can tell from a cylinder or a plate. The trajectory moves the vertex.
spec: psn-scenario/1
name: object_edge
description: A box corner (90 deg) approaches to 60 mm, turned 15 deg, and holds
config: ../psn4.yaml
duration_s: 3.0
seed: 390
object: {kind: edge, opening_deg: 90.0, bisector_deg: 105.0, face_length: 80.0}
trajectory:
  kind: piecewise
  interpolation: smooth
  waypoints:
    - {t: 0.0, q1: 0.0, q2: 100.0}
    - {t: 1.2, q1: 0.0, q2: 60.0}
    - {t: 3.0, q1: 0.0, q2: 60.0}
reflectance: {kind: constant, value: 0.8}
truth: {kind: fig2, noise_rms_mv: 1.0, adc_lsb_mv: 0.25}
