ekalibr_param: true        # write ekalibr_param.yaml (eKalibr's parameter file)
format: yaml               # yaml | json: format of the eKalibr parameter file (ekalibr_param.yaml / .json)
kalibr: true               # write Kalibr camchain(-imucam).yaml and imu.yaml
report: true               # write report.txt
plots: true               # write residuals.png
report_html: true          # write report.html (self-contained: verdicts, tables, figures)
report_pdf: true           # write report.pdf (the same figures, matplotlib PdfPages)
exports: []                # VIO configs into export/<consumer>/: openvins, vins, orbslam3, basalt, okvis, camera_info
rerun: true               # writes calibration.rrd in the run directory
viz: none                 # none | rerun (spawns the viewer when a display exists)
detection_images: true     # event front end: detections/<camera>_<t_ns>.png (SAE map + detected centres)
detection_image_every: 50  # one image per this many observations
frontend_image_every: 75  # rerun recording: the front end's intermediate images of every 75th window
