# A still event camera (240 x 180, strong radial distortion) in front of a monitor flashing a 10 x 7-square
# chessboard (9 x 6 inner corners, 30 mm) at 15 Hz, 150 views of 3 blink periods each; the camera moves for 0.2 s
# between views. Intrinsics from the blinking front end against the truth:
#   ekalibr-torch sim=blinking stages.frontend.mode=blinking
# 150 views: the fewest that meet fx, fy within 0.3 % and cx, cy within 0.5 px on every seed measured
# (python scripts/bench_blinking.py --sim configs/sim/blinking.yaml --seed S --views N, seeds 0-3):
#   150 views: fx -0.01 / +0.02 / +0.14 / -0.10 %, fy -0.00 / +0.05 / +0.14 / -0.09 %, cx -0.29 / +0.35 / +0.00 / -0.07 px,
#              cy +0.37 / +0.19 / +0.06 / -0.07 px (1 sigma cx 0.23-0.29, cy 0.17-0.19 px); ~30 s to simulate
#   100 views: cx +0.14 / +0.28 / +0.50 / -0.43 px (seed 2 misses), cy +0.27 / +0.24 / -0.40 / +0.31 px
#    60 views: cx -0.93 / +0.34 / -0.20 / +0.09 px, cy -0.04 / +0.22 / -0.72 / +0.29 px (seeds 0 and 2 miss)
# Conventions: dist in OpenCV order (k1, k2, p1, p2, k3); intensities relative; see ekalibr_torch/sim/_blinking.py.
kind: blinking
name: blinking_chessboard_240x180
camera: {name: cam0, width: 240, height: 180, fx: 210.0, fy: 209.0, cx: 121.3, cy: 88.6,
         dist: [-0.28, 0.09, 0.0005, -0.0003, 0.0]}
board: {type: chessboard, cols: 9, rows: 6, spacing: 0.03}
views: 150
periods_per_view: 3
blink_hz: 15.0
gap_s: 0.2
distance_m: 0.45
max_tilt_deg: 40.0
max_roll_deg: 15.0
white: 1.0
black: 0.08
contrast: 0.5
contrast_sigma: 0.05
latency_ms: 2.0
jitter_ms: 0.5
background_rate_hz: 0.2
