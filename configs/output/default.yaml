ekalibr_param: true
kalibr: true
report: true
plots: true
rerun: true               # writes calibration.rrd in the run directory
viz: none                 # none | rerun (spawns the viewer when a display exists)
