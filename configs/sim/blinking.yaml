# A still event camera (240 x 180, strong radial distortion) in front of a monitor flashing a 10 x 7-square
# chessboard (9 x 6 inner corners, 30 mm) at 15 Hz, 60 views of 3 blink periods each; the camera moves for 0.2 s
# between views. Intrinsics from the blinking front end against the truth:
#   ekalibr-torch sim=blinking stages.frontend.mode=blinking
# Conventions: dist in OpenCV order (k1, k2, p1, p2, k3); intensities relative; see ekalibr_torch/sim/_blinking.py.
kind: blinking
name: blinking_chessboard_240x180
camera: {name: cam0, width: 240, height: 180, fx: 210.0, fy: 209.0, cx: 121.3, cy: 88.6,
         dist: [-0.28, 0.09, 0.0005, -0.0003, 0.0]}
board: {type: chessboard, cols: 9, rows: 6, spacing: 0.03}
views: 60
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
