# The built-in default: the simulated DAVIS346-like stereo event rig with two IMUs (ekalibr_torch.sim).
source: sim
scenario: default          # "default" or a path to a scenario YAML (see configs/sim/)
duration_s: 30.0
detections: events         # events: run the event front end on the simulated events (default, ~3 min for 30 s);
                           # truth: the simulator's true imaged-ellipse centres + detection_noise_px (fast)
detection_noise_px: 0.2
intrinsics: estimate       # estimate: run the intrinsics stage (default); truth: start from and keep the true intrinsics
imus: true                 # false: simulate the cameras only (no IMU: the multi-camera calibration runs)
cameras: true              # false: simulate the IMUs only (no camera: the IMU-only multi-IMU calibration runs)
