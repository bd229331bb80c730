# The built-in default: the simulated DAVIS346-like stereo event rig with two IMUs (ekalibr_torch.sim).
source: sim
scenario: ${oc.select:sim,default}  # default | a name in configs/sim (or sim=NAME) | a scenario YAML path
duration_s: ${oc.select:sim.duration_s,30.0}  # seconds simulated (sim=NAME: that scenario's length)
detections: events         # events: run the event front end on the simulated events (default, ~3 min for 30 s);
                           # truth: the simulator's true imaged-ellipse centres + detection_noise_px (fast)
detection_noise_px: 0.2
intrinsics: estimate       # estimate: run the intrinsics stage (default); truth: start from and keep the true intrinsics
imus: true                 # false: simulate the cameras only (no IMU: the multi-camera calibration runs)
