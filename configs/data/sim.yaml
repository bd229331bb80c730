# The built-in default: the simulated DAVIS346-like stereo event rig with two IMUs (ekalibr_torch.sim).
source: sim
scenario: default          # "default" or a path to a scenario YAML (see configs/sim/)
duration_s: 30.0
detections: truth          # truth: the simulator's true ellipse centres + detection_noise_px; events: run the event front end
detection_noise_px: 0.2
intrinsics: truth          # truth: cameras start from (and keep) the true intrinsics; estimate: run the intrinsics stage
imus: true                 # false: simulate the cameras only (no IMU: the multi-camera calibration runs)
